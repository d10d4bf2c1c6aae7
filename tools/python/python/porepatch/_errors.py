"""The exceptions porepatch raises, each with the Rust library's message (which names the file
or object, the value and the rule it broke).

    Error                       every porepatch failure
    ├── NotFoundError           a ref, version or object that is not there   (also LookupError)
    ├── InputError              an argument or name that is not valid        (also ValueError)
    ├── IntegrityError          a file or object that breaks the format: a hash or size
    │                           mismatch, a malformed shard, table or manifest
    └── StoreError              I/O, network or concurrency trouble          (also OSError)

An index out of range raises Python's own IndexError, as any sequence does.
"""


class Error(Exception):
    """Every error porepatch raises (besides IndexError)."""


class NotFoundError(Error, LookupError):
    """A ref, version or object that the store does not hold."""


class InputError(Error, ValueError):
    """An argument, name or option that is not valid."""


class IntegrityError(Error):
    """A file or object that breaks a rule of the format (hash, size, structure)."""


class StoreError(Error, OSError):
    """Reading or writing the store failed: I/O, network after retries, a busy store."""


__all__ = ["Error", "NotFoundError", "InputError", "IntegrityError", "StoreError"]
