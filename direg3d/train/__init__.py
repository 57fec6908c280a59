"""Training, losses and evaluation (torch)."""
