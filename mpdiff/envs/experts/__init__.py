"""Scripted demonstrators that behave like a person with a gamepad (velocity-limited, delayed, imperfect)."""
