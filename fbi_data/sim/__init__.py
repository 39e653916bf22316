"""MuJoCo scenes (hand + object + optional table) and the scripted trajectory generator.

Modules: ``scene`` (MjSpec builder, stored-model compiler), ``rollout`` (generator), ``config``.
"""
