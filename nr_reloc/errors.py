"""Exceptions for bad input that the CLI and node report as one clear line, not a traceback."""


class NrRelocError(Exception):
    """Base class of the errors nr_reloc raises for bad input, data or configuration."""


class UsageError(NrRelocError):
    """A command-line argument that cannot work (a frame range past the end, a zero step, a rate of 0):
    the command line reports it as one line and exits with code 2, as argparse does."""
