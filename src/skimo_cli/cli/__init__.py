"""The command-line interface: typer + rich only (no torch, gymnasium or mujoco at import)."""
