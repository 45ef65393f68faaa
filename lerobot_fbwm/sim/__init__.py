"""The simulated tasks: envs, scripted experts, demo collection and rollouts."""
