"""The interactive two-click partition of one tooth (paper 001)."""
