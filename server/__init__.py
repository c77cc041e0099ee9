"""server: the RADS control service (control-loop thread, hardware backends, web API, CLI)."""
