"""Imports the built-in defenses so their decorators register them."""
