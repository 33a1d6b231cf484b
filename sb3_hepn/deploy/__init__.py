"""Deployment: ONNX export of trained actors and the robot-side Controller (no torch on the ONNX path)."""

from sb3_hepn.deploy.controller import Controller
from sb3_hepn.deploy.onnx_export import check_onnx, env_observations, export_actor_onnx, synthetic_observations

__all__ = ["Controller", "check_onnx", "env_observations", "export_actor_onnx", "synthetic_observations"]
