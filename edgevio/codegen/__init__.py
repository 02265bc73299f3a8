"""C code generation from the integer program: kernels calls, weights, harness, Makefile."""
