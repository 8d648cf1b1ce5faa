"""Batched Taichi MLS-MPM simulator of plasticine and kinematic LEAP hands."""
from ..hand.rotations import axis_angle_to_matrix, euler_to_matrix
from .hand_rig import HandPlacement
from .simulator import Scene, Simulator

__all__ = ["HandPlacement", "Scene", "Simulator", "axis_angle_to_matrix", "euler_to_matrix"]
