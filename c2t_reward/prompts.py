"""Prompt templates of the judges: a fixed text per focus, hashed into every label.

A prompt file (``c2t_reward/prompts/<name>.txt``, or any file given by path) starts with a header
of ``# key: value`` lines, then the prompt body::

    # c2t-prompt: 1
    # name: safety
    # focus: safety
    # description: safety-focused (TTC, harsh brakes, red-light risk before efficiency)
    You are a road-safety auditor. ...
    Situation 1: {caption_1}
    Situation 2: {caption_2}
    Which situation is safer? Answer only "1" or "2".

``focus`` is one of :data:`FOCUSES` (``default``, ``efficiency``, ``safety``, ``energy``: the
paper's common-sense prompt and its efficiency-, safety- and energy-focused variants). The body
must hold the placeholders ``{caption_1}`` and ``{caption_2}`` exactly once each, in that order
(what ``c2t_reward.judges.split_prompt`` needs), and ask for ``"1"`` or ``"2"``.

:attr:`Prompt.text` is the whole file (header included) and :attr:`Prompt.sha256` its sha256:
that text is what judges receive (``Judge.judge(prompt.text, c1, c2)``). An LLM judge turns it
into its query with :func:`render_prompt` (header dropped, placeholders filled); the rubric
judge reads the focus from the header with :func:`prompt_focus`.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from c2t_reward.records import RewardError

#: The focuses a prompt may declare.
FOCUSES: tuple[str, ...] = ("default", "efficiency", "safety", "energy")

#: Folder of the built-in prompt files.
PROMPT_DIR = Path(__file__).resolve().parent / "prompts"

#: Header tag and the version of the prompt-file format.
PROMPT_TAG = "c2t-prompt"

CAPTION_1 = "{caption_1}"
CAPTION_2 = "{caption_2}"


class PromptError(RewardError):
    """A prompt name or file is invalid (names the file and what was expected)."""


@dataclass(frozen=True)
class Prompt:
    """A loaded prompt template.

    Attributes:
        name: Its name (the header's ``name``).
        text: The whole file text (header included): what judges receive.
        focus: One of :data:`FOCUSES`.
        sha256: sha256 hex digest of ``text`` (UTF-8); keys every label.
        source: The file it was read from.
    """

    name: str
    text: str
    focus: str
    sha256: str
    source: str = ""

    @property
    def body(self) -> str:
        """The text without its header."""
        return split_header(self.text)[1]

    def render(self, caption_1: str, caption_2: str) -> str:
        """The query for an LLM: the body with both captions filled in."""
        return render_prompt(self.text, caption_1, caption_2)


def split_header(text: str) -> tuple[dict[str, str], str]:
    """The ``# key: value`` header of a prompt text, and the body after it."""
    header: dict[str, str] = {}
    lines = text.splitlines(keepends=True)
    i = 0
    while i < len(lines) and lines[i].startswith("#"):
        key, sep, value = lines[i][1:].partition(":")
        if sep:
            header[key.strip().lower()] = value.strip()
        i += 1
    if i:  # blank lines that set a header off belong to it (as in judges.prompt_body)
        while i < len(lines) and not lines[i].strip():
            i += 1
    return header, "".join(lines[i:])


def prompt_focus(text: str) -> str:
    """The focus a prompt text declares in its header (``default`` when it declares none)."""
    focus = split_header(text)[0].get("focus", "default").lower()
    return focus if focus in FOCUSES else "default"


def render_prompt(text: str, caption_1: str, caption_2: str) -> str:
    """The query for an LLM judge: the prompt body with the two captions filled in.

    The body is split at the placeholders and the captions put in between (never
    ``str.format``), so braces in a caption or a template are safe. A body without both
    placeholders, in order, gets the captions appended as ``Situation 1/2`` lines.
    """
    body = split_header(text)[1]
    before, sep, rest = body.partition(CAPTION_1)
    between, sep2, after = rest.partition(CAPTION_2)
    if sep and sep2:
        return f"{before}{caption_1}{between}{caption_2}{after}"
    return f"{body.rstrip()}\n\nSituation 1: {caption_1}\nSituation 2: {caption_2}\n"


def builtin_prompts() -> list[str]:
    """Names of the built-in prompts."""
    return sorted(p.stem for p in PROMPT_DIR.glob("*.txt"))


def parse_prompt(text: str, source: str = "<prompt>") -> Prompt:
    """Validate a prompt text and return it as a :class:`Prompt`.

    Raises:
        PromptError: The header lacks the tag, name or a valid focus, or the body lacks a
            placeholder or the "1"/"2" instruction.
    """
    header, body = split_header(text)
    if PROMPT_TAG not in header:
        raise PromptError(f"{source}: a prompt file starts with a '# {PROMPT_TAG}: 1' header line")
    name = header.get("name", "")
    if not name:
        raise PromptError(f"{source}: the header needs a '# name: <name>' line")
    focus = header.get("focus", "").lower()
    if focus not in FOCUSES:
        raise PromptError(
            f"{source}: header 'focus' must be one of {', '.join(FOCUSES)}, got {focus or None!r}"
        )
    for placeholder in (CAPTION_1, CAPTION_2):
        count = body.count(placeholder)
        if count != 1:
            raise PromptError(
                f"{source}: the prompt body must hold the placeholder {placeholder} exactly "
                f"once, found it {count} times"
            )
    if body.index(CAPTION_1) > body.index(CAPTION_2):
        raise PromptError(f"{source}: {CAPTION_1} must come before {CAPTION_2}")
    if '"1"' not in body or '"2"' not in body:
        raise PromptError(f'{source}: the prompt body must ask to answer only "1" or "2"')
    digest = hashlib.sha256(text.encode("utf-8")).hexdigest()
    return Prompt(name=name, text=text, focus=focus, sha256=digest, source=source)


def load_prompt(name_or_path: str | os.PathLike) -> Prompt:
    """A built-in prompt by name (``default``, ``efficiency``, ``safety``, ``energy``) or a file.

    Raises:
        PromptError: Unknown name, unreadable file, or an invalid prompt.
    """
    spec = str(name_or_path)
    builtin = PROMPT_DIR / f"{spec}.txt"
    if os.sep not in spec and "/" not in spec and builtin.is_file():
        path = builtin
    else:
        path = Path(spec)
        if not path.is_file():
            raise PromptError(
                f"unknown prompt {spec!r}: not a built-in ({', '.join(builtin_prompts())}) "
                "and no such file"
            )
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PromptError(f"{path}: cannot read the prompt: {exc}") from None
    return parse_prompt(text, str(path))


__all__ = [
    "FOCUSES",
    "PROMPT_DIR",
    "Prompt",
    "PromptError",
    "builtin_prompts",
    "load_prompt",
    "parse_prompt",
    "prompt_focus",
    "render_prompt",
    "split_header",
]
