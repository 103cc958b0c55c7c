"""Closed-form physics used as oracles and to choose numerical settings."""
