"""Signal selectors in Foxglove message-path style: ``TOPIC.FIELD[INDEX].FIELD...``.

Examples::

    /motor/current.data
    /platform/joint_states.position[yaw]     # index by joint name, looked up in `name`
    /platform/joint_states.effort[0]
    /dynamic_joint_states.interface_values[yaw].values[effort]
    "/odd.topic".data                         # a quoted topic may contain dots

A name index on a list field is resolved through the sibling list of names of the same message:
``name``, ``names``, ``joint_names`` or ``interface_names``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from camplat_ident.errors import CamplatError, OptionError

_NAME_LISTS = ("name", "names", "joint_names", "interface_names")
_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[[^\[\]]+\])*)")
_INDEX = re.compile(r"\[([^\[\]]+)\]")
EXAMPLE = "/platform/joint_states.position[yaw]"


class SelectorError(CamplatError):
    """A selector is malformed or does not match the log."""


class SelectorSyntaxError(SelectorError, OptionError):
    """A selector that cannot be read: a usage error (exit 2), not a fact of the log."""


@dataclass(frozen=True)
class Step:
    """One field of a path, with optional indices (int position or a name)."""

    field: str
    indices: tuple[int | str, ...] = ()

    def __str__(self) -> str:
        return self.field + "".join(f"[{i}]" for i in self.indices)


@dataclass(frozen=True)
class Selector:
    """A parsed selector: the topic and the path of fields inside its messages."""

    topic: str
    path: tuple[Step, ...]

    def __str__(self) -> str:
        topic = f'"{self.topic}"' if "." in self.topic else self.topic
        return topic + "".join(f".{s}" for s in self.path)


def parse_selector(text: str, option: str = "selector") -> Selector:
    """Parse ``TOPIC.FIELD[INDEX]...``.

    Raises
    ------
    SelectorError
        With the offending text and an example.
    """
    raw = text.strip()
    hint = f"expected TOPIC.FIELD[INDEX], e.g. {option} {EXAMPLE}"
    if raw.startswith('"'):
        end = raw.find('"', 1)
        if end < 0:
            msg = f"{option} {text!r}: unterminated quoted topic; {hint}"
            raise SelectorSyntaxError(msg)
        topic, rest = raw[1:end], raw[end + 1 :]
        if not rest.startswith("."):
            msg = f"{option} {text!r}: no field after the topic; {hint}"
            raise SelectorSyntaxError(msg)
        rest = rest[1:]
    else:
        dot = raw.find(".")
        if dot <= 0:
            msg = f"{option} {text!r}: no field after the topic; {hint}"
            raise SelectorSyntaxError(msg)
        topic, rest = raw[:dot], raw[dot + 1 :]
    if not topic:
        msg = f"{option} {text!r}: empty topic; {hint}"
        raise SelectorSyntaxError(msg)
    steps = []
    for part in rest.split("."):
        m = _STEP.fullmatch(part)
        if m is None:
            msg = f"{option} {text!r}: cannot read field {part!r}; {hint}"
            raise SelectorSyntaxError(msg)
        indices: list[int | str] = []
        for idx in _INDEX.findall(m.group(2)):
            token = idx.strip().strip("'\"")
            if not token:
                msg = f"{option} {text!r}: empty index; {hint}"
                raise SelectorSyntaxError(msg)
            indices.append(int(token) if re.fullmatch(r"-?\d+", token) else token)
        steps.append(Step(m.group(1), tuple(indices)))
    return Selector(topic, tuple(steps))


def _get(obj: object, name: str) -> object:
    if isinstance(obj, dict):
        return obj[name]
    return getattr(obj, name)


def _has(obj: object, name: str) -> bool:
    if isinstance(obj, dict):
        return name in obj
    return hasattr(obj, name)


def resolve(message: object, path: tuple[Step, ...]) -> object:
    """The value at ``path`` in a decoded message (attribute or dict access).

    Raises
    ------
    KeyError, IndexError, AttributeError, TypeError
        When the path does not exist in this message; callers turn these into SelectorError.
    """
    current = message
    for step in path:
        parent = current
        current = _get(current, step.field)
        for index in step.indices:
            if isinstance(index, int):
                current = current[index]  # type: ignore[index]
                continue
            for names_field in _NAME_LISTS:
                if _has(parent, names_field):
                    names = list(_get(parent, names_field))  # type: ignore[call-overload]
                    if index in names:
                        current = current[names.index(index)]  # type: ignore[index]
                        break
            else:
                msg = f"no entry named {index!r} in {', '.join(_NAME_LISTS)} of {step.field}"
                raise KeyError(msg)
    return current
