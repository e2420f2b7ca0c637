"""tclewm_rl.trainers."""
