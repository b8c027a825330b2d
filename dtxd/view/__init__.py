"""Seeing the robot: the live viewer, its scene, recordings and screenshots."""
