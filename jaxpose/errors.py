"""Errors raised on bad input. Each message names the file, entry or array at fault."""


class JaxposeInputError(ValueError):
    """Input that jaxpose cannot use: a malformed file, entry, array or setting."""
