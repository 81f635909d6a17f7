"""Manipulation: scripted experts, demonstrations and the fixed bc-transformer policy."""
