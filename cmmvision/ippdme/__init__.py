"""I++ DME (VDMA 8722): protocol grammar, transport, client and a virtual CMM."""
