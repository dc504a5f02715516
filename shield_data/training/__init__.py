"""Learning insertion policies: the agents, their data, acting in sim, the actor/learner system, and the runs it leaves."""
