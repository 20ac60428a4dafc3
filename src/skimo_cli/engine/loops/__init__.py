"""Run loops: they orchestrate samplers, learners, logs and checkpoints; they never print."""
