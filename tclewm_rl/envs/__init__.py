"""tclewm_rl.envs."""
