"""The judge interface: which of two captions describes better traffic, under a prompt.

Every judge (``rubric``, ``llama_cpp``, ``openai``) implements :class:`Judge`. A judgment is
``1`` (the first caption is better), ``2`` (the second is better) or ``None`` (undecided).
Judges are used offline only; their answers are cached in the label store.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Literal

Verdict = Literal[1, 2] | None


class Judge(ABC):
    """A pairwise preference judge.

    Attributes:
        name: Short judge kind (``rubric``, ``llama_cpp``, ``openai``).
    """

    name: str = "judge"

    @property
    @abstractmethod
    def model_id(self) -> str:
        """Identifier of the judging model and its settings, hashed into every label key."""

    @abstractmethod
    def judge(self, prompt: str, caption_1: str, caption_2: str) -> Verdict:
        """Compare two captions under ``prompt``: 1, 2 or None (undecided)."""

    def judge_many(self, prompt: str, pairs: Sequence[tuple[str, str]]) -> list[Verdict]:
        """Judge several pairs (judges with batching or concurrency override this)."""
        return [self.judge(prompt, a, b) for a, b in pairs]

    def complete_many(
        self,
        texts: Sequence[str],
        *,
        max_tokens: int,
        stop: Sequence[str] = (),
        answer_cue: str = "",
    ) -> list[str]:
        """Generate a reply to each text (the LLM back ends; used by the LLM controller).

        Args:
            texts: Prompts, each sent as one user turn (chat) or as plain text.
            max_tokens: Most tokens generated per reply.
            stop: Strings that end a reply (not included in it).
            answer_cue: Text that starts the reply (pre-filled; not included in it).

        Raises:
            NotImplementedError: The judge has no model that writes text (the rubric).
        """
        raise NotImplementedError(f"the {self.name} judge does not generate text")

    def close(self) -> None:  # noqa: B027 - optional hook, most judges hold nothing
        """Release resources (models, connections)."""
