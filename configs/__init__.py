"""Shipped vehicle configs (package data, ``tiltsil.configs``); see docs/configuration.md."""
