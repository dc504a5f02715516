"""The learners (DDPG, SAC, RLPD) behind one protocol, their networks and their files."""
