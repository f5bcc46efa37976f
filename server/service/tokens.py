"""Bearer tokens: generated with ``secrets``, stored only as sha256 digests.

Tokens are 256-bit random strings, not passwords, so a fast unsalted hash is
enough: nobody can brute-force 2^256, and a fast hash lets us look a robot up
by its digest with an index instead of checking every row.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

ROBOT_TOKEN_PREFIX = "evr_"
OPERATOR_TOKEN_PREFIX = "evo_"


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def new_robot_token() -> str:
    return ROBOT_TOKEN_PREFIX + secrets.token_urlsafe(32)


def new_operator_token() -> str:
    return OPERATOR_TOKEN_PREFIX + secrets.token_urlsafe(32)


def same_token(candidate: str, expected_digest: str) -> bool:
    return hmac.compare_digest(hash_token(candidate), expected_digest)
