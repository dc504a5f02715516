"""The actor/learner system: the run and its books, the synchronous and asynchronous loops, their processes."""
