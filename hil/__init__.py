"""The swappable hardware interface (`Fleet`), its backends, and everything that crosses it."""
