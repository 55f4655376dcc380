"""The one base class of the errors a user can act on.

Every error that a wrong input causes (a broken dataset, mesh or checkpoint, a bad setting) derives from
:class:`CaretError`, beside its usual built-in base, and its message says what is wrong and what to do. The
command line prints such errors as one ``error:`` line without a traceback (``--debug`` shows it).
"""


class CaretError(Exception):
    """An error caused by the user's input; its message says what is wrong and what to do."""
