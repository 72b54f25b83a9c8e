"""Process-wide runtime services every layer may use: XLA compiler options
(``compiler_options``), host memory (``host_memory``), device meshes and shardings
(``sharding``), progress bars (``progress``), the output-folder check by a real write
(``output_folder``), quiet abandoned checkpoint reads (``abandoned_reads``) and the benchmarks'
timing, memory and machine helpers (``benchmarking``). Nothing here imports another layer."""
