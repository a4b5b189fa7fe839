"""spacedeform: cage-based space deformation with OpenCL cage coordinates."""
