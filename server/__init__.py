"""evohil server: the FastAPI shell around the pure evolution core."""
