"""The root of the errors the policy server and client raise on purpose."""

from __future__ import annotations


class DeployError(Exception):
    """A policy-serving problem: a bad request, an undecodable frame, a server that answered an error."""


class BadArgument(DeployError, ValueError):
    """A client or server argument outside what is supported."""
