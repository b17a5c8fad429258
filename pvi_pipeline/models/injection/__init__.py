"""models/injection."""
