"""HTTP routes: jobs (/v1/jobs...), health (/livez, /readyz), metrics (/metrics)."""
