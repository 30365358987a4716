"""What the clients raise on purpose: one base class, the server's refusals, and outages."""

from __future__ import annotations

import httpx

from den3d_client.results import Problem


class Den3dClientError(Exception):
    """Base class of everything the client raises on purpose (an answer it cannot read, too)."""


class Den3dAPIError(Den3dClientError):
    """The server answered with an error; :attr:`problem` is its RFC 9457 problem detail."""

    def __init__(self, problem: Problem, headers: httpx.Headers | None = None) -> None:
        super().__init__(f"{problem.status} {problem.title}: {problem.detail}")
        self.problem = problem
        self.status = problem.status
        self.detail = problem.detail
        self.headers = headers or httpx.Headers()


class Den3dConnectionError(Den3dClientError):
    """The server could not be reached (or stopped answering) after every retry."""
