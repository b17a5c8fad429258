"""Shared names and typed records that keep the layers in agreement."""
