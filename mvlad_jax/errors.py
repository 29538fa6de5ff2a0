"""Errors that the CLI reports as one line and a non-zero exit (no traceback): bad input, not bugs."""


class MvladError(Exception):
  """Bad user input: a file, field or key that is missing, malformed or inconsistent. The message names it."""


class ConfigError(MvladError):
  """A config file, key or value is wrong."""


class DataError(MvladError):
  """A dataset file, table, field or sample is missing or malformed."""


class CheckpointError(MvladError):
  """A checkpoint or Hugging Face folder is missing, incomplete or inconsistent."""


class Terminated(BaseException):
  """SIGTERM arrived (raised by the handler of ``raise_on_sigterm``): unwinds like Ctrl-C, so temp files go away."""


def raise_on_sigterm():
  """SIGTERM raises Terminated in the main thread (the CLI reports it and exits 143, writing nothing partial).

  Returns the previous handler (None when not in the main thread, where SIGTERM is left alone)."""
  import signal

  def handler(signum, frame):
    raise Terminated()

  try:
    return signal.signal(signal.SIGTERM, handler)
  except ValueError:
    return None


DISK_FULL_ERRNOS = (28, 27, 122)  # ENOSPC, EFBIG (RLIMIT_FSIZE), EDQUOT
