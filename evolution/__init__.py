"""The pure evolution core: genome spaces, directions, optimizers, the surrogate.  numpy, pycma and stdlib only, no I/O."""
