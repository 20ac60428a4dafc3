"""Offline datasets: the project's own format, and the sources that produce it."""
