"""Errors raised by models: bad model files, names, training and data arguments."""

from __future__ import annotations


class ModelError(ValueError):
    """A model, checkpoint, training setting or labelled data set that cannot be used.

    One clear line saying what and where; the CLI reports it as a usage error (exit 2).
    """
