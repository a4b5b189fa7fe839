"""What runs the kernels: the OpenCL engine (devices, contexts, programs), the kernel host shared
by the OpenCL methods, and progress bars."""
