"""tclewm_rl.analysis."""
