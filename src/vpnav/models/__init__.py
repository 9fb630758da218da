"""Neural models, one readable file each (VPNet)."""
