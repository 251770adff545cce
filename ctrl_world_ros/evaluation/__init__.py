"""Evaluations: prediction quality of world models (and, later, policies in imagination)."""
