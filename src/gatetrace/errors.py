"""The one exception type that the command line turns into a one-line message, and the words
its messages count in."""


class GatetraceError(Exception):
    """A problem with the user's input (config, file, argument, observation).

    The message is one sentence that names what is wrong and, where it helps, what is allowed.
    The CLI prints it without a traceback and exits with status 2.
    """


def noun(n: int, word: str, plural: str | None = None) -> str:
    """``word`` for one, else its plural (``word + "s"`` unless given): the noun before a list
    of ``n`` names ("unknown env setting: x", "unknown env settings: x, y")."""
    return word if n == 1 else (plural or word + "s")


def counted(n: int, word: str, plural: str | None = None) -> str:
    """``n`` and its noun, the count in words a message gives: "1 value", "2,048 values"."""
    return f"{n:,} {noun(n, word, plural)}"


def either(choices: tuple[str, ...] | list[str]) -> str:
    """The allowed values a message names: "'m' or 'ft'", "'a', 'b' or 'c'"."""
    quoted = [repr(c) for c in choices]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " or " + quoted[-1]


def check_kind(value: object, kind: type | tuple[type, ...], what: str, hint: str = "") -> None:
    """Refuse (one :class:`GatetraceError` naming ``what``) a ``value`` that is no ``kind``:
    an argument of the wrong type to a public function, which was else an ``AttributeError``
    from deep inside ("config must be a RolloutConfig, got dict"); ``hint``, if given, follows
    in parentheses (how to make one)."""
    if isinstance(value, kind):
        return
    kinds = kind if isinstance(kind, tuple) else (kind,)
    names = [k.__name__ for k in kinds if k is not type(None)]
    names[0] = ("an " if names[0][0] in "AEIOU" else "a ") + names[0]
    allowed = " or ".join(names + (["None"] if type(None) in kinds else []))
    more = f" ({hint})" if hint else ""
    raise GatetraceError(f"{what} must be {allowed}{more}, got {type(value).__name__}")
