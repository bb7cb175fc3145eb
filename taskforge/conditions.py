"""The ``when:`` conditions of reset steps: a tiny, safe boolean language, never ``eval``.

Grammar::

    expr := term ("or" term)*
    term := factor ("and" factor)*
    factor := "not" factor | "(" expr ")" | "true" | "false" | name
    name := "last." flag | "first"

``last.<flag>`` is a flag of the previous episode's outcome (``terminated``, ``truncated``,
``docked`` ...); ``first`` is true before the first episode, when every ``last.`` flag is false.
Names are checked against the flags the task's terms can set when the task is composed.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Mapping

from taskforge.errors import ConfigError, UnknownNameError

_TOKEN = re.compile(r"\s*(?:(\()|(\))|([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)?))")

Condition = Callable[[Mapping[str, bool]], bool]
#: Flags every episode has.
BASE_FLAGS = ("terminated", "truncated", "first")


def parse(text: str, flags: Iterable[str], path: str) -> Condition:
    """Compile ``text`` to a function of the outcome flags; ConfigError at ``path`` if invalid."""
    tokens = _tokenize(text, path)
    known = set(flags) | set(BASE_FLAGS)
    parser = _Parser(tokens, known, path, text)
    fn = parser.expr()
    if parser.pos != len(tokens):
        raise ConfigError(path, "a condition like 'not last.docked'", text,
                          hint=f"unexpected {tokens[parser.pos]!r}")
    return fn


def _tokenize(text: str, path: str) -> list[str]:
    if not isinstance(text, str):
        raise ConfigError(path, "a condition string like 'not last.docked'", text)
    tokens, pos = [], 0
    text = text.rstrip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            raise ConfigError(path, "a condition of names, not/and/or and parentheses", text,
                              hint=f"cannot read {text[pos:].strip()!r}")
        tokens.append(m.group(m.lastindex))
        pos = m.end()
    if not tokens:
        raise ConfigError(path, "a non-empty condition", text)
    return tokens


class _Parser:
    def __init__(self, tokens: list[str], known: set[str], path: str, text: str):
        self.tokens, self.known, self.path, self.text = tokens, known, path, text
        self.pos = 0

    def _peek(self) -> str | None:
        return self.tokens[self.pos] if self.pos < len(self.tokens) else None

    def _take(self) -> str:
        tok = self._peek()
        if tok is None:
            raise ConfigError(self.path, "a complete condition", self.text, hint="ends too early")
        self.pos += 1
        return tok

    def expr(self) -> Condition:
        parts = [self.term()]
        while self._peek() == "or":
            self._take()
            parts.append(self.term())
        return parts[0] if len(parts) == 1 else (lambda o, p=tuple(parts): any(f(o) for f in p))

    def term(self) -> Condition:
        parts = [self.factor()]
        while self._peek() == "and":
            self._take()
            parts.append(self.factor())
        return parts[0] if len(parts) == 1 else (lambda o, p=tuple(parts): all(f(o) for f in p))

    def factor(self) -> Condition:
        tok = self._take()
        if tok == "not":
            inner = self.factor()
            return lambda o: not inner(o)
        if tok == "(":
            inner = self.expr()
            if self._take() != ")":
                raise ConfigError(self.path, "a closing ')'", self.text)
            return inner
        if tok in ("true", "false"):
            value = tok == "true"
            return lambda o: value
        return self._name(tok)

    def _name(self, tok: str) -> Condition:
        if tok == "first":
            return lambda o: bool(o.get("first", False))
        if not tok.startswith("last."):
            raise ConfigError(self.path, "'first' or 'last.<flag>'", tok,
                              hint=f"in condition {self.text!r}")
        flag = tok[5:]
        if flag not in self.known or flag == "first":
            choices = sorted(self.known - {"first"})
            raise UnknownNameError(self.path, "outcome flag", flag, choices)
        return lambda o: bool(o.get(flag, False))
