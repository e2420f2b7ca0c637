"""tclewm_rl.losses."""
