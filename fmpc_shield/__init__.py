"""fmpc-shield (public surface assembled once all modules land)."""
