"""The one error type users see: a message naming the file, line or field that is wrong."""


class ApclabError(Exception):
    """A bad input or a refused operation. The CLI prints `apclab: error: <message>` and exits 2."""


def where(path: object, line: int | None = None) -> str:
    """`file:line` prefix for messages about a file."""
    return f"{path}:{line}" if line is not None else f"{path}"


class ApclabWarning(UserWarning):
    """Something the user should know that does not stop the command (a damaged checkpoint passed over). The CLI
    prints `apclab: warning: <message>`."""


class Interrupted(ApclabError):
    """Training stopped by SIGTERM or SIGINT after writing a checkpoint at the update it had reached."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum


class Stopped(KeyboardInterrupt):
    """A signal (SIGTERM from a scheduler) turned into an interrupt, as Ctrl-C is: the CLI exits 128 + `signum`."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum
