"""Process-wide runtime settings every layer may use: XLA compiler options, host memory, device
meshes and shardings, progress bars."""
