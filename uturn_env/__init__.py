"""uturn_env: the minimum-time U-turn of Tavernini et al. (2013) as a Gymnasium environment."""
