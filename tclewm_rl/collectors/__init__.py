"""tclewm_rl.collectors."""
