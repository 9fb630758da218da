"""Agents: objects that map observations to actions (random, oracle, follower, VPNet)."""
