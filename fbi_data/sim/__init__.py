"""MuJoCo scenes (hand + object + optional table) and the scripted trajectory generator."""

from fbi_data.sim.scene import Scene, SceneConfig, build_scene, compile_model_xml

__all__ = ["Scene", "SceneConfig", "build_scene", "compile_model_xml"]
