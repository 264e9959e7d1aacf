"""DiMP tracker family."""
