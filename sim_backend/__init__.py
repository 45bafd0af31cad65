"""The simulation backend: the paper's plant, the DSP's loops and controllers, and the virtual devices.

Importing the package does nothing: the kernels' cache is checked by the kernel modules themselves
(sim_backend/jit_cache.py), so that a process that needs only the error classes or the parameters
does not pay for it.
"""
