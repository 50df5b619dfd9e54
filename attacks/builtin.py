"""Imports the built-in attacks so their decorators register them."""
