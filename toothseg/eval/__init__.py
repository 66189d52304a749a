"""Evaluation and test data: metrics, synthetic jaws, simulated clicks, resolution variants.

Nothing in production (``io``, ``geometry``, ``auto``, ``interactive``, ``ct``) imports this
package.
"""
