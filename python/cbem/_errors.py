"""The exceptions cbem raises. Every message is the runner's own one line."""


class Error(Exception):
    """Base class of every error cbem raises."""


class InputError(Error, ValueError):
    """Bad input or settings: an undecodable or mismatched view, an out-of-range option."""


class FileError(Error, OSError):
    """A file or folder that is missing or cannot be read or written (including the model
    folder and the onnxruntime library)."""
