"""The one exception the client raises for a refusal: the server's problem+json, typed."""

from __future__ import annotations

from typing import Any, Dict, Optional


class SlamdError(Exception):
    """A request the server refused (4xx/5xx), or one that never got an answer.

    ``code`` is the problem's stable snake_case code (``negative_dt``, ``session_not_found``,
    ``seq_out_of_order``, …) that programs should match on; ``detail`` is for people.
    Transport failures (connection refused, timeouts) have ``status`` 0 and code
    ``transport``.
    """

    def __init__(
        self,
        status: int,
        code: str,
        detail: str,
        problem: Optional[Dict[str, Any]] = None,
        retry_after: Optional[float] = None,
    ) -> None:
        super().__init__(f"{status} {code}: {detail}")
        self.status = status
        self.code = code
        self.detail = detail
        #: The whole problem+json body (``type``, ``title``, ``step``, ``sighting``, …).
        self.problem: Dict[str, Any] = problem or {}
        #: Seconds from ``Retry-After``, on 429 and 503 answers that carry it.
        self.retry_after = retry_after

    @property
    def step(self) -> Optional[int]:
        """Index of the step the refusal is about, if the server named one."""
        return self.problem.get("step")

    @property
    def sighting(self) -> Optional[int]:
        """Index of the sighting within that step, if the server named one."""
        return self.problem.get("sighting")

    @property
    def retryable(self) -> bool:
        """Whether sending the same request again may succeed: no answer at all, a full or
        failing disk (503 ``storage_unavailable``) or a rate limit (429 ``rate_limited``)."""
        return self.status == 0 or self.code in ("storage_unavailable", "rate_limited")
