"""Scoring predictions: the nuScenes leaderboard's metrics, the diversity metrics, the off-road maps."""
