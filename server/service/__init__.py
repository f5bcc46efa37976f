"""The run service: connects the pure evolution core to the store.  No HTTP here."""
