"""Errors that the CLI reports as one line and a non-zero exit (no traceback): bad input, not bugs."""


class MvladError(Exception):
  """Bad user input: a file, field or key that is missing, malformed or inconsistent. The message names it."""


class ConfigError(MvladError):
  """A config file, key or value is wrong."""


class DataError(MvladError):
  """A dataset file, table, field or sample is missing or malformed."""


class CheckpointError(MvladError):
  """A checkpoint or Hugging Face folder is missing, incomplete or inconsistent."""
