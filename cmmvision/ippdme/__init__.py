"""I++ DME (VDMA 8722): protocol grammar, transport, client and server plumbing.

The simulated machine behind the server is :mod:`cmmvision.virtualcmm`.
"""
