"""Navigation environments: the discrete graph setting (reset/step, plain data in and out)."""
