"""What the learners learn from: the replay, the one road into it, demonstrations, observation rows, the VAE."""
