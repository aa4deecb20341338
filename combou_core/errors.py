"""One base class for every error caused by user input: the CLI prints it as one line and exits 2."""


class CombouError(ValueError):
    """Bad user input (config, data, env, path). The message names the thing to fix."""
