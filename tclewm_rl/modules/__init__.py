"""tclewm_rl.modules."""
