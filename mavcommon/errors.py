"""Root of the deliberate-error tree shared by the companion and the code both ends speak.

The shared code (signing keys, ``.params`` files) raises :class:`ConfigError` subclasses; the
companion re-exports these two classes as ``companion.errors.CompanionError`` / ``ConfigError`` and
builds the rest of its tree on them, so ``companion.cli.main`` turns a bad key file or a malformed
``.params`` file into a usage error like any other configuration error.
"""

from __future__ import annotations

__all__ = ["CompanionError", "ConfigError"]


class CompanionError(Exception):
    """Base of every error the companion raises on purpose."""


class ConfigError(CompanionError, ValueError):
    """A configuration value is missing, of the wrong type or out of range. The message names the key."""
