"""Studies that reproduce the seeds and validate the certificates; product code never imports
them (they import product code)."""
