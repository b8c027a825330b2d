"""Perception: pure functions that turn camera frames and audio into DTXNET's inputs."""
