"""An OpenAI-compatible chat endpoint as a pairwise judge (vLLM, Ollama, llama.cpp server, OpenAI).

Standard library only (``urllib``). Each judgment is one ``POST {base_url}/chat/completions``
with the filled prompt as a user message, ``max_tokens=1``, the judge's temperature, top-p and
seed, and ``logprobs`` with ``top_logprobs`` asked for:

- When the reply carries log-probabilities for "1" and/or "2" (stripped of spaces) on its first
  token, they decide: at temperature 0 the likelier wins (an answer missing from the listed
  ``top_logprobs`` counts as probability 0: it is below all of them), and ``margin`` makes
  close calls undecided. Above temperature 0 the server's sampled token is the answer (the
  server sampled it with ``seed``), and ``margin`` still applies.
- Otherwise the answer is the reply's first non-space character, if it is 1 or 2; else undecided.
- A server that rejects ``logprobs`` with a 4xx naming it is asked again without, and no more.

``endpoint="completions"`` uses the legacy ``POST {base_url}/completions`` with the plain prompt
instead, for base models (which have no chat template and continue text rather than answer):
the prompt then ends with ``answer_cue`` (default ``"\\nAnswer:"``; gemma's tokenizer, which
spells " 1" as two tokens, wants ``"\\nAnswer: "``), as the in-process judge does.

Requests that fail with 429, a 5xx, a timeout or a connection error are retried with exponential
backoff (``Retry-After`` is honoured); when all attempts fail, :class:`JudgeUnreachableError`
(connection errors) or :class:`JudgeServerError` (HTTP errors) names the URL and what to check.
``judge_many`` runs up to ``concurrency`` requests at once.

Settings come from the arguments or the environment: ``C2T_OPENAI_BASE_URL`` (e.g.
``http://127.0.0.1:8000/v1``), ``C2T_OPENAI_MODEL`` and ``OPENAI_API_KEY`` (optional for local
servers). ``model_id`` names the model and the settings, not the URL, so cached labels survive a
change of host or port.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import math
import os
import random
import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal

from c2t_reward.prefer.judges import (
    JudgeConfigError,
    check_sampling,
    verdict_from_logits,
)
from c2t_reward.prefer.judges.base import Judge, Verdict
from c2t_reward.prefer.prompts import fill_prompt
from c2t_reward.records import RewardError

ENV_BASE_URL = "C2T_OPENAI_BASE_URL"
ENV_MODEL = "C2T_OPENAI_MODEL"
ENV_API_KEY = "OPENAI_API_KEY"

_RETRYABLE_ERRORS = (
    urllib.error.URLError,  # connection refused, DNS failure (HTTPError is caught before it)
    http.client.HTTPException,  # e.g. RemoteDisconnected, IncompleteRead
    ConnectionError,
    TimeoutError,
    socket.timeout,
)


class JudgeServerError(RewardError, RuntimeError):
    """An OpenAI-compatible server answered with an error that retries did not clear.

    Attributes:
        url: The endpoint that was asked.
        status: The last HTTP status (``None`` when no response came).
    """

    def __init__(self, message: str, *, url: str, status: int | None = None) -> None:
        super().__init__(message)
        self.url = url
        self.status = status


class JudgeUnreachableError(JudgeServerError):
    """No OpenAI-compatible server answered at the URL (refused, timed out, unknown host)."""


class OpenAIJudge(Judge):
    """A model behind an OpenAI-compatible ``/chat/completions`` endpoint.

    Args:
        base_url: API root, up to and including ``/v1`` (default ``$C2T_OPENAI_BASE_URL``).
        model: Model name the server knows (default ``$C2T_OPENAI_MODEL``).
        api_key: Bearer token (default ``$OPENAI_API_KEY``; none is sent when unset).
        temperature: 0 for the likelier answer; > 0 samples (paper: 0 proprietary, 0.1 open).
        top_p: Nucleus (paper: 1.0).
        seed: Sent to the server, which uses it when it samples.
        margin: Undecided when the two-way answer probabilities (from logprobs) differ by less.
        concurrency: Requests ``judge_many`` keeps in flight at most.
        timeout_s: Per-request timeout in seconds.
        max_retries: Retries after the first attempt, on 429, 5xx and connection errors.
        backoff_s: First retry delay; doubled each retry, up to ``max_backoff_s``.
        max_backoff_s: Longest delay between attempts.
        logprobs: Ask for the first token's log-probabilities.
        top_logprobs: How many alternatives to ask for.
        endpoint: ``chat`` (``/chat/completions``) or ``completions`` (plain text, base models).
        answer_cue: With ``endpoint="completions"``, text that ends the prompt.
    """

    name = "openai"

    def __init__(
        self,
        base_url: str | None = None,
        model: str | None = None,
        api_key: str | None = None,
        *,
        temperature: float = 0.0,
        top_p: float = 1.0,
        seed: int = 0,
        margin: float = 0.0,
        concurrency: int = 4,
        timeout_s: float = 60.0,
        max_retries: int = 4,
        backoff_s: float = 0.5,
        max_backoff_s: float = 30.0,
        logprobs: bool = True,
        top_logprobs: int = 5,
        endpoint: Literal["chat", "completions"] = "chat",
        answer_cue: str = "\nAnswer:",
    ) -> None:
        check_sampling(temperature, top_p, margin)
        base_url = base_url or os.environ.get(ENV_BASE_URL)
        model = model or os.environ.get(ENV_MODEL)
        if not base_url:
            raise JudgeConfigError(
                f"openai judge base_url: not given and {ENV_BASE_URL} is unset; expected the "
                "API root of an OpenAI-compatible server, e.g. http://127.0.0.1:8000/v1"
            )
        if not base_url.startswith(("http://", "https://")):
            raise JudgeConfigError(
                f"openai judge base_url: expected http(s)://..., got {base_url!r}"
            )
        if not model:
            raise JudgeConfigError(
                f"openai judge model: not given and {ENV_MODEL} is unset; expected the model "
                "name the server serves (see GET <base_url>/models)"
            )
        if concurrency < 1 or max_retries < 0 or timeout_s <= 0 or backoff_s < 0:
            raise JudgeConfigError(
                "openai judge: expected concurrency >= 1, max_retries >= 0, timeout_s > 0 and "
                f"backoff_s >= 0, got {concurrency}, {max_retries}, {timeout_s}, {backoff_s}"
            )
        if not 1 <= top_logprobs <= 20:
            raise JudgeConfigError(f"openai judge top_logprobs: expected 1..20, got {top_logprobs}")
        if endpoint not in ("chat", "completions"):
            raise JudgeConfigError(
                f"openai judge endpoint: expected chat or completions, got {endpoint!r}"
            )
        self.endpoint = endpoint
        self.answer_cue = answer_cue if endpoint == "completions" else ""
        self.base_url = base_url.rstrip("/")
        self.url = f"{self.base_url}/{'chat/completions' if endpoint == 'chat' else 'completions'}"
        self.model = model
        self._api_key = api_key if api_key is not None else os.environ.get(ENV_API_KEY)
        self.temperature = float(temperature)
        self.top_p = float(top_p)
        self.seed = int(seed)
        self.margin = float(margin)
        self.concurrency = int(concurrency)
        self.timeout_s = float(timeout_s)
        self.max_retries = int(max_retries)
        self.backoff_s = float(backoff_s)
        self.max_backoff_s = float(max_backoff_s)
        self.top_logprobs = int(top_logprobs)
        self._logprobs = logprobs
        self._lock = threading.Lock()
        self._in_flight = 0
        self.peak_in_flight = 0
        """Most requests that were in flight at once (for checking the concurrency bound)."""
        self._counters = {"calls": 0, "prompt_tokens": 0, "completion_tokens": 0}
        self._counters |= {"usage_reported": 0, "retries": 0}

    @property
    def model_id(self) -> str:
        """``openai:<model>:<settings that change answers>``."""
        settings = f"temperature={self.temperature:g},top_p={self.top_p:g}"
        if self.endpoint == "completions":
            settings = f"completions,cue={json.dumps(self.answer_cue)},{settings}"
        if self.temperature > 0.0:
            settings += f",seed={self.seed}"
        return f"openai:{self.model}:{settings},margin={self.margin:g}"

    def judge(self, prompt: str, caption_1: str, caption_2: str) -> Verdict:
        """Compare two captions: 1, 2 or None."""
        text = fill_prompt(prompt, caption_1, caption_2)
        if self.answer_cue:
            text = text.rstrip() + self.answer_cue
        return self._verdict(self._complete(text))

    def judge_many(self, prompt: str, pairs: Sequence[tuple[str, str]]) -> list[Verdict]:
        """Judge pairs with up to ``concurrency`` requests in flight; answers keep pair order."""
        fill_prompt(prompt, "", "")  # a bad template fails once, before any request
        if len(pairs) <= 1 or self.concurrency == 1:
            return [self.judge(prompt, a, b) for a, b in pairs]
        pool = ThreadPoolExecutor(max_workers=min(self.concurrency, len(pairs)))
        try:
            return list(pool.map(lambda pair: self.judge(prompt, *pair), pairs))
        except BaseException:
            # An unreachable server fails every request: do not retry each pair in turn.
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        finally:
            pool.shutdown(wait=True)

    def complete_many(
        self,
        texts: Sequence[str],
        *,
        max_tokens: int,
        stop: Sequence[str] = (),
        answer_cue: str = "",
    ) -> list[str]:
        """Generate a reply to each text, up to ``concurrency`` requests in flight, in order.

        Chat endpoint: the text is one user message (``answer_cue`` must be empty: a chat
        reply cannot be pre-filled portably). Completions endpoint: the text plus
        ``answer_cue`` is the prompt. Sent with the judge's temperature, top-p and seed, and
        ``stop``; retried and reported as :meth:`judge` requests are.

        Raises:
            JudgeConfigError: ``max_tokens`` < 1, or a cue with the chat endpoint.
            JudgeServerError: The server failed (see the module docstring).
        """
        if max_tokens < 1:
            raise JudgeConfigError(f"openai judge max_tokens: expected >= 1, got {max_tokens}")
        if answer_cue and self.endpoint == "chat":
            raise JudgeConfigError(
                "openai judge: a pre-filled answer cue needs endpoint='completions'"
            )

        def one(text: str) -> str:
            body: dict[str, Any] = {"model": self.model}
            if self.endpoint == "chat":
                body["messages"] = [{"role": "user", "content": text}]
            else:
                body["prompt"] = text + answer_cue
            body |= {
                "max_tokens": int(max_tokens),
                "temperature": self.temperature,
                "top_p": self.top_p,
                "seed": self.seed,
                "n": 1,
                "stream": False,
            }
            if stop:
                body["stop"] = list(stop)
            return self._reply_text(self._post(body))

        if len(texts) <= 1 or self.concurrency == 1:
            return [one(text) for text in texts]
        pool = ThreadPoolExecutor(max_workers=min(self.concurrency, len(texts)))
        try:
            return list(pool.map(one, texts))
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        finally:
            pool.shutdown(wait=True)

    def _reply_text(self, reply: dict[str, Any]) -> str:
        """The text of a reply's first choice (chat ``message.content`` or completions
        ``text``)."""
        try:
            choice = reply["choices"][0]
            if self.endpoint == "chat":
                return str((choice.get("message") or {}).get("content") or "")
            return str(choice.get("text") or "")
        except (KeyError, IndexError, TypeError, AttributeError) as exc:
            raise JudgeServerError(
                f"openai judge: {self.url} sent a reply without choices[0] "
                f"{'message' if self.endpoint == 'chat' else 'text'}: {json.dumps(reply)[:200]}",
                url=self.url,
            ) from exc

    # -- One request -----------------------------------------------------------------------------

    def _complete(self, text: str) -> dict[str, Any]:
        body: dict[str, Any] = {"model": self.model}
        if self.endpoint == "chat":
            body["messages"] = [{"role": "user", "content": text}]
        else:
            body["prompt"] = text
        body |= {
            "max_tokens": 1,
            "temperature": self.temperature,
            "top_p": self.top_p,
            "seed": self.seed,
            "n": 1,
            "stream": False,
        }
        if self._logprobs and self.endpoint == "chat":
            body["logprobs"] = True
            body["top_logprobs"] = self.top_logprobs
        elif self._logprobs:
            body["logprobs"] = self.top_logprobs  # the legacy API's form
        try:
            return self._post(body)
        except JudgeServerError as exc:
            rejects_logprobs = (
                exc.status is not None and 400 <= exc.status < 500 and "logprobs" in str(exc)
            )
            if not (self._logprobs and rejects_logprobs):
                raise
            self._logprobs = False  # this server does not do logprobs: read the text only
            body.pop("logprobs")
            body.pop("top_logprobs", None)
            return self._post(body)

    def _post(self, body: dict[str, Any]) -> dict[str, Any]:
        data = json.dumps(body).encode("utf-8")
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        last_error = ""
        last_status: int | None = None
        attempts = self.max_retries + 1
        for attempt in range(attempts):
            retry_after: float | None = None
            request = urllib.request.Request(self.url, data=data, headers=headers, method="POST")
            try:
                with (
                    self._counting(),
                    urllib.request.urlopen(request, timeout=self.timeout_s) as response,
                ):
                    reply = json.loads(response.read().decode("utf-8"))
                self._count_usage(reply)
                return reply
            except urllib.error.HTTPError as exc:
                detail = _error_detail(exc)
                last_status, last_error = exc.code, f"HTTP {exc.code}: {detail}"
                if exc.code != 429 and exc.code < 500:
                    raise JudgeServerError(
                        f"openai judge: {self.url} answered {last_error}; check the model name "
                        f"({self.model!r}), the API key and the request settings",
                        url=self.url,
                        status=exc.code,
                    ) from exc
                retry_after = _retry_after_s(exc)
            except _RETRYABLE_ERRORS as exc:
                last_status, last_error = None, f"{type(exc).__name__}: {_reason(exc)}"
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise JudgeServerError(
                    f"openai judge: {self.url} answered with something that is not UTF-8 JSON "
                    f"({exc}); check that base_url is the API root (ending in /v1)",
                    url=self.url,
                ) from None
            if attempt + 1 < attempts:
                with self._lock:
                    self._counters["retries"] += 1
                delay = min(self.max_backoff_s, self.backoff_s * 2.0**attempt)
                if retry_after is not None:
                    delay = min(self.max_backoff_s, max(delay, retry_after))
                time.sleep(delay * (1.0 + 0.1 * random.random()))  # jitter unsyncs the threads
        if last_status is None:
            raise JudgeUnreachableError(
                f"openai judge: cannot reach {self.url} after {attempts} attempts (last: "
                f"{last_error}); check that the server is running and that base_url / "
                f"{ENV_BASE_URL} points at its API root (e.g. http://127.0.0.1:8000/v1)",
                url=self.url,
            )
        raise JudgeServerError(
            f"openai judge: {self.url} kept failing after {attempts} attempts (last: "
            f"{last_error}); check the server's logs and load",
            url=self.url,
            status=last_status,
        )

    def counters(self) -> dict[str, int]:
        """Running totals since the judge was made: ``calls`` (answered requests),
        ``prompt_tokens`` and ``completion_tokens`` (summed from the replies' ``usage``, which
        OpenAI, vLLM and llama.cpp's server send), ``usage_reported`` (replies that had it) and
        ``retries`` (failed attempts tried again)."""
        with self._lock:
            return dict(self._counters)

    def _count_usage(self, reply: Any) -> None:
        usage = reply.get("usage") if isinstance(reply, dict) else None
        with self._lock:
            self._counters["calls"] += 1
            if isinstance(usage, dict):
                self._counters["usage_reported"] += 1
                for key in ("prompt_tokens", "completion_tokens"):
                    value = usage.get(key)
                    if isinstance(value, int) and value >= 0:
                        self._counters[key] += value

    @contextlib.contextmanager
    def _counting(self) -> Any:
        with self._lock:
            self._in_flight += 1
            self.peak_in_flight = max(self.peak_in_flight, self._in_flight)
        try:
            yield
        finally:
            with self._lock:
                self._in_flight -= 1

    # -- Reading the answer ----------------------------------------------------------------------

    def _verdict(self, reply: dict[str, Any]) -> Verdict:
        try:
            choice = reply["choices"][0]
            if self.endpoint == "chat":
                content = (choice.get("message") or {}).get("content") or ""
            else:
                content = choice.get("text") or ""
        except (KeyError, IndexError, TypeError, AttributeError) as exc:
            raise JudgeServerError(
                f"openai judge: {self.url} sent a reply without choices[0] "
                f"{'message' if self.endpoint == 'chat' else 'text'}: {json.dumps(reply)[:200]}",
                url=self.url,
            ) from exc
        stripped = content.lstrip()
        text_answer: Verdict = None
        if stripped[:1] == "1":
            text_answer = 1
        elif stripped[:1] == "2":
            text_answer = 2
        probabilities = _answer_probabilities(choice.get("logprobs"), self.url)
        if probabilities is None:
            return text_answer
        p_1, p_2 = probabilities
        decided = verdict_from_logits(
            _log(p_1), _log(p_2), temperature=0.0, top_p=1.0, margin=self.margin, rng=None
        )
        if decided is None or self.temperature == 0.0:
            return decided
        return text_answer  # sampled by the server at this temperature, with our seed


def _answer_probabilities(logprobs: Any, url: str = "") -> tuple[float, float] | None:
    """Probabilities of "1" and "2" as the first token, or None when the reply has neither.

    Reads the chat form (``content[0]`` with its ``top_logprobs`` list) and the legacy
    completions form (``top_logprobs[0]``, a token-to-logprob mapping).
    """
    candidates: list[tuple[Any, Any]] = []
    try:
        if isinstance(logprobs.get("content"), list):
            first = logprobs["content"][0]
            candidates = [(first.get("token"), first.get("logprob"))]
            candidates += [
                (c.get("token"), c.get("logprob")) for c in first.get("top_logprobs") or []
            ]
        else:
            candidates = list(logprobs["top_logprobs"][0].items())
    except (KeyError, IndexError, TypeError, AttributeError):
        return None
    probability = {"1": 0.0, "2": 0.0}
    seen: set[str] = set()
    for token, logprob in candidates:
        if not isinstance(token, str) or not isinstance(logprob, int | float) or token in seen:
            continue
        if not -math.inf <= logprob <= 0.0:  # a log-probability is <= 0: a broken reply
            raise JudgeServerError(
                f"openai judge: the reply's logprob of token {token!r} is {logprob}, not a "
                "log-probability (<= 0); check the server",
                url=url,
            )
        seen.add(token)  # the sampled token is listed among the top ones too
        answer = token.strip()
        if answer in probability:
            probability[answer] += math.exp(logprob)
    if probability["1"] == 0.0 and probability["2"] == 0.0:
        return None
    return probability["1"], probability["2"]


def _log(p: float) -> float:
    return math.log(p) if p > 0.0 else -math.inf


def _error_detail(exc: urllib.error.HTTPError) -> str:
    try:
        text = exc.read().decode("utf-8", errors="replace")
    except OSError:
        text = ""
    return " ".join(text.split())[:300] or str(exc.reason)


def _retry_after_s(exc: urllib.error.HTTPError) -> float | None:
    value = exc.headers.get("Retry-After") if exc.headers else None
    try:
        return max(0.0, float(value)) if value is not None else None
    except ValueError:
        return None  # an HTTP date: fall back to the exponential delay


def _reason(exc: BaseException) -> str:
    reason = getattr(exc, "reason", None)
    return str(reason if reason is not None else exc) or type(exc).__name__
