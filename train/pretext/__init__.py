"""Pretext tasks: one small module each, plugged into the one model."""
