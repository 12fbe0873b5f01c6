"""C code generation of the real-time step (CasADi codegen + gcc), and its ctypes binding."""
