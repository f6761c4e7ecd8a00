"""Planning with the hierarchy: the APC agent (`hierarchy`), learning its subgoal policy (`learn`), the
primitive-action planners it is compared with (`search`) and the model-free actor-critic (`actor_critic`)."""
