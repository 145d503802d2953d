"""Paired closed-loop rollouts of map-source variants (`rollout`), their resumable per-episode
journal (`journal`) and the ``simbench rollout`` command (`commands`).
"""
