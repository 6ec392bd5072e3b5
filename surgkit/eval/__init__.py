"""Evaluators behind `surgkit eval --metric NAME`."""
