"""Acting in sim: the trained network as a policy, the episode actor, its corrector and the curricula."""
