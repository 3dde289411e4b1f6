"""The I++ DME scanner: characters, tags, spaces, numbers, strings, and two readers.

No I/O, and no rules beyond the lexical ones.  Three layers:

* the lexical checks every line goes through (:func:`check_chars`,
  :func:`read_tag`, :func:`unspace`) and the literals (:func:`scan_number`,
  validated character by character per the 1.4.3 grammar before
  :func:`float` sees it; :func:`scan_string`);
* NIST's **flat token list** of a strict command's arguments
  (:func:`nist_tokens`, tokens of the :data:`Tok` kinds).  NIST's command
  rules (:mod:`~cmmvision.ippdme.protocol.nist`) are written over it because
  they decide the error number by token position.  :func:`fast_nist_tokens`
  is the one-regex fast path for well-formed lines: the same tokens and the
  typed arguments in one pass; at the first doubt it gives up and the
  careful scanner produces the exact NIST error.  :func:`tree_from_tokens`
  builds the typed arguments from checked tokens;
* :class:`Reader`, the recursive descent of the lenient grammar (any
  nesting, groups in responses) straight into the syntax tree.

Single pass, no backtracking: a typical line scans in microseconds
(``benchmarks/bench_protocol.py``).
"""

from __future__ import annotations

import re
from typing import Final, NewType, TypeAlias

from cmmvision.ippdme.protocol.syntax import (
    CODE_ARGS,
    CODE_BADARG,
    CODE_CHAR,
    CODE_SPACE6,
    CODE_TAG,
    EVENT_TAG,
    Arg,
    EventTag,
    Name,
    Number,
    ParseError,
    String,
)

__all__ = ["Tok", "COMMA", "DOT", "PEMPTY", "PNUM", "PIJK", "NUM", "STR", "KW", "ETAGK",
           "Token", "TokenValue", "KEYWORDS", "ILLEGAL", "IDENT", "strip_crlf",
           "check_chars", "read_tag", "unspace", "scan_number", "scan_string",
           "parse_number", "nist_tokens", "fast_nist_tokens", "tree_from_tokens", "Reader"]

# Keywords NIST's command parser knows (anything else is "BAD KEYWORD", 0502).
KEYWORDS: Final = frozenset({
    "Accel", "Act", "Alignment", "Approach", "A", "B", "CollisionVolume", "C", "Def", "Dis",
    "ER", "FoundTool", "GoToPar", "Id", "IJK", "JogDisplayCsy", "JogMoveCsy", "MachineCsy",
    "Max", "Min", "MoveableMachineCsy", "MoveAuto", "MoveMan", "MultipleArmCsy", "Name",
    "OBB", "PartCsy", "Phi", "PtMeasPar", "Q", "Retract", "Rotate", "R", "Search",
    "SensorCsy", "Speed", "Switch", "Time", "Tool", "X", "Y", "Z",
})


ILLEGAL = re.compile(r"[^\x20-\x7e]")
IDENT = re.compile(r"[A-Za-z][A-Za-z0-9]*")
_MANTISSA = re.compile(r"[+-]?[0-9.]*")
_EXPONENT = re.compile(r"[eE][+-]?([0-9]*)")
_ETAG = re.compile(r"E[0-9]{4}")
_BAD_SPACE = re.compile(r"(?<![(), ]) +(?![(), ])")



# ------------------------------------------------------------- lexical layer


def strip_crlf(line: str) -> str:
    if line.endswith("\r\n"):
        return line[:-2]
    return line


def check_chars(line: str, tag: str | None) -> None:
    m = ILLEGAL.search(line)
    if m is not None:
        raise ParseError(f"ILLEGAL CHARACTER {ord(m.group()):#04x} AT COLUMN {m.start() + 1}",
                         CODE_CHAR, tag=tag)


def read_tag(line: str, *, response: bool) -> str:
    """Validate columns 1-6 (tag and its space) and return the tag."""
    if len(line) < 5 or not line[1:5].isdigit() or not line[1:5].isascii():
        raise ParseError("BAD TAG CHARACTER", CODE_TAG)
    if len(line) < 6 or line[5] != " ":
        raise ParseError("SPACE MISSING AFTER TAG", CODE_SPACE6)
    c0 = line[0]
    tag = line[:5]
    if c0 == "E":
        if tag == EVENT_TAG and not response:
            raise ParseError("TAG NUMBER OUT OF RANGE FOR EVENT TAG", CODE_TAG)
    elif "0" <= c0 <= "9":
        if tag == "00000" and not response:
            raise ParseError("TAG NUMBER OUT OF RANGE FOR COMMAND TAG", CODE_TAG)
    else:
        raise ParseError("BAD TAG CHARACTER", CODE_TAG)
    return tag


def unspace(body: str, tag: str | None, *, trailing_ok: bool) -> str:
    """Remove the optional spaces of ``body`` (the text after the tag's space).

    Spaces are legal only next to ``(``, ``)`` or ``,`` (before or after) and
    inside strings; anything else is ILLEGAL SPACE (0502).  This runs before
    anything else is parsed, as in NIST's parser, so it decides the error
    number when a line has several faults.  ``trailing_ok`` allows spaces at
    the very end after a ``)`` (NIST accepts them; 1.4.3 does not).
    """
    if " " not in body:
        return body
    # A maximal run of spaces is illegal when neither its left neighbour nor its
    # right neighbour is one of "(),"; string contents are exempt.  Splitting
    # at the quotes leaves the outside parts at even indices, and a part's
    # ends then stand for a quote or the line end, neither of which is "(),".
    parts = body.split('"')
    for k in range(0, len(parts), 2):
        part = parts[k]
        if " " in part:
            if _BAD_SPACE.search(part) is not None:
                raise ParseError("ILLEGAL SPACE", CODE_ARGS, tag=tag)
            parts[k] = part.replace(" ", "")
    if not trailing_ok and len(parts) % 2 == 1 and body.endswith(" "):
        raise ParseError("ILLEGAL SPACE", CODE_ARGS, tag=tag)
    return '"'.join(parts)


def scan_number(s: str, i: int, tag: str | None, name: str | None) -> tuple[Number, int]:
    """Scan a number starting at ``s[i]`` (a sign, digit or point)."""
    m = _MANTISSA.match(s, i)
    assert m is not None
    mant = m.group()
    j = m.end()
    body = mant[1:] if mant[:1] in "+-" else mant
    dots = body.count(".")
    if dots > 1:
        raise ParseError("BAD NUMBER TWO DECIMAL POINTS", CODE_BADARG, tag=tag, name=name)
    digits = len(body) - dots
    if digits == 0:
        raise ParseError("BAD NUMBER NO DIGITS", CODE_BADARG, tag=tag, name=name)
    if digits > 16:
        raise ParseError("BAD NUMBER MORE THAN 16 DIGITS", CODE_BADARG, tag=tag, name=name)
    if j < len(s) and s[j] in "eE":
        e = _EXPONENT.match(s, j)
        assert e is not None
        if not 1 <= len(e.group(1)) <= 3:
            raise ParseError("BAD E NUMBER EXPONENT MUST HAVE ONE TWO OR THREE DIGITS",
                             CODE_BADARG, tag=tag, name=name)
        j = e.end()
    text = s[i:j]
    return Number(float(text), text), j


def scan_string(s: str, i: int, tag: str | None, name: str | None) -> tuple[String, int]:
    """Scan a string whose opening quote is ``s[i]``."""
    j = s.find('"', i + 1)
    if j < 0 or j == i + 1:
        raise ParseError("BAD STRING", CODE_BADARG, tag=tag, name=name)
    return String(s[i + 1:j]), j + 1


def parse_number(text: str) -> float:
    """Parse one I++ number literal (the whole of ``text``).

    Raises
    ------
    ParseError
        If ``text`` is not a number per the 1.4.3 grammar (code 0509).
    """
    if not text or text[0] not in "+-.0123456789":
        raise ParseError("BAD NUMBER NO DIGITS", CODE_BADARG)
    num, j = scan_number(text, 0, None, None)
    if j != len(text):
        raise ParseError("BAD CHARACTER AFTER NUMBER", CODE_BADARG)
    return num.value


# ------------------------------------------- NIST's flat tokens (strict commands)


#: The kind of one token of NIST's flat argument list.  Plain ints at run time
#: (the rules compare kinds in tight loops, where an IntEnum is measurably slower),
#: a distinct type for mypy.
Tok = NewType("Tok", int)

COMMA = Tok(0)   #: ``,``
DOT = Tok(1)     #: ``.`` between keywords
PEMPTY = Tok(2)  #: ``()``
PNUM = Tok(3)    #: ``(number)``, value the :class:`Number`
PIJK = Tok(4)    #: ``(i, j, k)`` after ``IJK``, value three :class:`Number`
NUM = Tok(5)     #: a number argument, value the :class:`Number`
STR = Tok(6)     #: a string argument, value the :class:`String`
KW = Tok(7)      #: a keyword NIST knows, value the word
ETAGK = Tok(8)   #: an event tag, value the tag

#: A token's value: a node, three numbers, a word, or nothing (punctuation).
TokenValue: TypeAlias = Number | String | str | tuple[Number, ...] | None
#: ``(kind, value)``: plain tuples, since a line builds tens of them (an
#: object per token would slow the strict parser down measurably).
Token: TypeAlias = tuple[Tok, TokenValue]


def nist_tokens(s: str, i: int, tag: str, name: str) -> tuple[list[Token], int]:
    """NIST's flat argument components of ``s`` from ``i`` up to the closing ``)``.

    Returns the components and the index after the closing parenthesis.
    Parentheses are legal only as ``()``, ``(number)`` and, after ``IJK``,
    ``(n, n, n)``: I++ DME 1.4 commands need nothing else.
    """
    comps: list[Token] = []
    n = len(s)
    while True:
        if i >= n:
            raise ParseError("BAD COMMAND ARGUMENTS", CODE_ARGS, tag=tag, name=name)
        c = s[i]
        if c == ")":
            return comps, i + 1
        d = s[i + 1] if i + 1 < n else ""
        if c == ",":
            comps.append((COMMA, None))
            i += 1
        elif c == "." and "A" <= d <= "Z":
            comps.append((DOT, None))
            i += 1
        elif c == "(" and d == ")":
            comps.append((PEMPTY, None))
            i += 2
        elif c == "(" and d != "" and d in "+-.0123456789":
            if comps and comps[-1] == (KW, "IJK"):
                vals = []
                i += 1
                for k in range(3):
                    if k:
                        if i >= n or s[i] != ",":
                            raise ParseError("BAD IJK NUMBERS", CODE_ARGS, tag=tag, name=name)
                        i += 1
                    if i >= n or s[i] not in "+-.0123456789":
                        raise ParseError("BAD IJK NUMBERS", CODE_ARGS, tag=tag, name=name)
                    num, i = scan_number(s, i, tag, name)
                    vals.append(num)
                if i >= n or s[i] != ")":
                    raise ParseError("BAD IJK NUMBERS", CODE_ARGS, tag=tag, name=name)
                comps.append((PIJK, tuple(vals)))
                i += 1
            else:
                num, i = scan_number(s, i + 1, tag, name)
                if i >= n or s[i] != ")":
                    raise ParseError("BAD COMMAND ARGUMENTS", CODE_ARGS, tag=tag, name=name)
                comps.append((PNUM, num))
                i += 1
        elif c == '"':
            st, i = scan_string(s, i, tag, name)
            comps.append((STR, st))
        elif c in "+-.0123456789":
            num, i = scan_number(s, i, tag, name)
            comps.append((NUM, num))
        elif "A" <= c <= "Z":
            m = IDENT.match(s, i)
            assert m is not None
            word = m.group()
            if _ETAG.fullmatch(word):
                comps.append((ETAGK, word))
            elif word in KEYWORDS:
                comps.append((KW, word))
            else:
                raise ParseError("BAD KEYWORD", CODE_ARGS, tag=tag, name=name)
            i = m.end()
            if i >= n or s[i] not in ".,()":
                raise ParseError("BAD CHARACTER AFTER KEYWORD", CODE_ARGS, tag=tag, name=name)
        else:
            raise ParseError("BAD COMMAND ARGUMENTS", CODE_ARGS, tag=tag, name=name)


_NUM_RE = r"[+-]?[0-9.]*(?:[eE][+-]?[0-9]*)?"
_FAST_ITEM = re.compile(
    r"(?:([A-Z][A-Za-z0-9]*(?:\.[A-Z][A-Za-z0-9]*)*)"          # 1 path
    rf"(\((?:({_NUM_RE})|({_NUM_RE}),({_NUM_RE}),({_NUM_RE}))?\))?"  # 2 parens, 3 value, 4-6 ijk
    rf"|({_NUM_RE})"                                             # 7 number
    r'|"([ !#-~]+)")'                                            # 8 string
    r"([,)])")                                                   # 9 delimiter


def _fast_number(text: str | None) -> Number | None:
    """A number literal if it is valid per the grammar, else ``None``."""
    if not text:
        return None
    if "e" in text or "E" in text:
        try:
            return scan_number(text, 0, None, None)[0]
        except ParseError:
            return None
    mant = text[1:] if text[0] in "+-" else text
    dots = mant.count(".")
    if dots > 1 or not 1 <= len(mant) - dots <= 16:
        return None
    return Number(float(text), text)


def fast_nist_tokens(s: str, i: int
                     ) -> tuple[list[Token], tuple[Arg, ...], int] | None:
    """Components and arguments of a well-formed argument list, in one pass.

    Covers the lines that :func:`nist_tokens` accepts (items such as
    ``Tool.PtMeasPar.Speed(5)``, ``X()``, ``IJK(0, 0, 1)``, numbers, strings,
    enums, event tags); returns ``None`` at the first doubt so that the
    careful scanner produces the exact NIST error.
    """
    comps: list[Token] = []
    args: list[Arg] = []
    if s[i:i + 1] == ")":
        return comps, (), i + 1
    n = len(s)
    match = _FAST_ITEM.match
    append = comps.append
    while i < n:
        m = match(s, i)
        if m is None:
            return None
        path, paren, val, ii, jj, kk, num, st, delim = m.groups()
        if path is not None:
            parts = path.split(".")
            for k, word in enumerate(parts):
                if k:
                    append((DOT, None))
                if word in KEYWORDS:
                    append((KW, word))
                elif _ETAG.fullmatch(word):
                    append((ETAGK, word))
                else:
                    return None
            if paren is None:
                if len(parts) == 1 and comps[-1][0] == ETAGK:
                    args.append(EventTag(path))
                else:
                    args.append(Name(path, None))
            elif ii is not None:
                if parts[-1] != "IJK":
                    return None
                ni, nj, nk = _fast_number(ii), _fast_number(jj), _fast_number(kk)
                if ni is None or nj is None or nk is None:
                    return None
                trio = (ni, nj, nk)
                append((PIJK, trio))
                args.append(Name(path, trio))
            elif val is not None and val != "":
                v = _fast_number(val)
                if v is None or parts[-1] == "IJK":
                    return None
                append((PNUM, v))
                args.append(Name(path, (v,)))
            elif val == "":
                return None
            else:
                append((PEMPTY, None))
                args.append(Name(path, ()))
        elif st is not None:
            sv = String(st)
            append((STR, sv))
            args.append(sv)
        else:
            v = _fast_number(num)
            if v is None:
                return None
            append((NUM, v))
            args.append(v)
        i = m.end()
        if delim == ")":
            return comps, tuple(args), i
        append((COMMA, None))
    return None
def tree_from_tokens(comps: list[Token], tag: str, name: str
                         ) -> tuple[Arg, ...]:
    """Build the typed arguments from validated NIST components."""
    args: list[Arg] = []
    k = 0
    n = len(comps)
    while k < n:
        kind, val = comps[k]
        if kind == NUM or kind == STR:
            args.append(val)  # type: ignore[arg-type]
            k += 1
        elif kind == ETAGK:
            args.append(EventTag(str(val)))
            k += 1
        elif kind == KW:
            parts = [str(val)]
            k += 1
            while k + 1 < n and comps[k][0] == DOT and comps[k + 1][0] == KW:
                parts.append(str(comps[k + 1][1]))
                k += 2
            cargs: tuple[Arg, ...] | None = None
            if k < n:
                kk, vv = comps[k]
                if kk == PEMPTY:
                    cargs = ()
                    k += 1
                elif kk == PNUM:
                    cargs = (vv,)  # type: ignore[assignment]
                    k += 1
                elif kk == PIJK:
                    cargs = vv  # type: ignore[assignment]
                    k += 1
            args.append(Name(".".join(parts), cargs))
        else:
            raise ParseError("BAD ARGUMENTS", CODE_ARGS, tag=tag, name=name)
        if k < n:
            if comps[k][0] != COMMA or k + 1 == n:
                raise ParseError("BAD ARGUMENTS", CODE_ARGS, tag=tag, name=name)
            k += 1
    return tuple(args)


# ---------------------------------------------------- grammar (recursive descent)


class Reader:
    """Recursive descent over an unspaced argument text (the lenient grammar)."""

    __slots__ = ("s", "n", "tag", "name", "groups")

    def __init__(self, s: str, tag: str | None, name: str | None, *, groups: bool) -> None:
        self.s = s
        self.n = len(s)
        self.tag = tag
        self.name = name
        self.groups = groups

    def fail(self, reason: str, code: int = CODE_ARGS) -> ParseError:
        return ParseError(reason, code, tag=self.tag, name=self.name)

    def arglist(self, i: int, close: str) -> tuple[tuple[Arg, ...], int]:
        """Arguments from ``i`` up to ``close`` (``")"`` or ``""`` for end of text)."""
        s, n = self.s, self.n
        args: list[Arg] = []
        if close:
            if i < n and s[i] == close:
                return (), i + 1
        elif i >= n:
            return (), i
        while True:
            a, i = self.arg(i)
            args.append(a)
            if i >= n:
                if close:
                    raise self.fail("MISSING CLOSING PARENTHESIS")
                return tuple(args), i
            c = s[i]
            if c == ",":
                i += 1
                continue
            if close and c == close:
                return tuple(args), i + 1
            raise self.fail(f"UNEXPECTED {c!r} AFTER ARGUMENT")

    def arg(self, i: int) -> tuple[Arg, int]:
        s, n = self.s, self.n
        if i >= n:
            raise self.fail("MISSING ARGUMENT")
        c = s[i]
        if c == '"':
            return scan_string(s, i, self.tag, self.name)
        if c in "+-.0123456789":
            return scan_number(s, i, self.tag, self.name)
        if c == "(" and self.groups:
            inner, j = self.arglist(i + 1, ")")
            return Name("", inner), j
        m = IDENT.match(s, i)
        if m is None:
            raise self.fail(f"UNEXPECTED {c!r}")
        word = m.group()
        j = m.end()
        if j < n and s[j] == "." and j + 1 < n and s[j + 1].isalpha():
            parts = [word]
            while j < n and s[j] == ".":
                m = IDENT.match(s, j + 1)
                if m is None:
                    raise self.fail("BAD DOTS")
                parts.append(m.group())
                j = m.end()
            word = ".".join(parts)
        elif _ETAG.fullmatch(word) and (j >= n or s[j] != "("):
            return EventTag(word), j
        if j < n and s[j] == "(":
            inner, j = self.arglist(j + 1, ")")
            return Name(word, inner), j
        return Name(word, None), j

