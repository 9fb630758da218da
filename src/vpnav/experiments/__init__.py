"""Experiments: the VPN-Synth world build, the ablation grid and the demo, each a sequence of stages."""
