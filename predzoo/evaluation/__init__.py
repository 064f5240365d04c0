"""Scoring predictions: nuScenes leaderboard metrics, diversity metrics and the challenge submission JSON."""
