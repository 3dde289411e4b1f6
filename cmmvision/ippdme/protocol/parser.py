"""The two entry points: a command line or a response line into the syntax tree.

Each runs the scanner (:mod:`~cmmvision.ippdme.protocol.scanner`) and, in
strict mode, NIST's rules (:mod:`~cmmvision.ippdme.protocol.nist`), in the
order that decides which error a line with several faults gets: characters,
tag, spaces, name, arguments, tag kind.  No I/O.
"""

from __future__ import annotations

from cmmvision.ippdme.protocol.nist import check_command, check_data, error_record
from cmmvision.ippdme.protocol.scanner import (
    IDENT,
    ILLEGAL,
    Reader,
    check_chars,
    fast_nist_tokens,
    nist_tokens,
    read_tag,
    strip_crlf,
    tree_from_tokens,
    unspace,
)
from cmmvision.ippdme.protocol.syntax import (
    ACK,
    CODE_ARGS,
    CODE_CMD,
    CODE_PROTO,
    CODE_TAG,
    COMMANDS_14,
    DONE,
    ERROR,
    EVENT_TAG,
    KINDS,
    Command,
    ParseError,
    Response,
    is_event_name,
)

__all__ = ["parse_command", "parse_response"]


def parse_command(line: str, *, strict: bool = True) -> Command:
    """Parse a client command line.

    Parameters
    ----------
    line : str
        ``TTTTT Name(args)``, optionally ending in CR LF.
    strict : bool
        ``True``: the I++ DME 1.4 commands with NIST's argument rules (unknown
        names are 0507).  ``False``: the grammar only (any command name,
        including dotted vendor names, any nesting).

    Returns
    -------
    Command

    Raises
    ------
    ParseError
        For a malformed line; ``.code`` is the I++ error number (0001, 0002,
        0007, 0502, 0507, 0509, 1007) and ``.tag`` the line's tag when it
        was readable.
    """
    line = strip_crlf(line)
    bad = ILLEGAL.search(line)
    if bad is not None:
        # junk after a complete command is NIST's "bad character after command
        # end" (0507) whatever the junk is; otherwise a stray byte is 0007
        try:
            cmd = parse_command(line[:bad.start()], strict=strict)
        except ParseError as exc:
            if exc.reason != "BAD CHARACTER AFTER COMMAND END":
                check_chars(line, line[:5] if len(line) >= 5 else None)
            raise
        raise ParseError("BAD CHARACTER AFTER COMMAND END", CODE_CMD, tag=cmd.tag, name=cmd.name)
    tag = read_tag(line, response=False)
    body = unspace(line[6:], tag, trailing_ok=False)
    m = IDENT.match(body)
    j = m.end() if m is not None else 0
    if not strict:
        while m is not None and j < len(body) and body[j] == ".":
            m = IDENT.match(body, j + 1)
            j = m.end() if m is not None else j
    name = body[:j]
    if not name or j >= len(body) or body[j] != "(" or (strict and name not in COMMANDS_14):
        raise ParseError("BAD COMMAND NAME", CODE_CMD, tag=tag)
    if strict:
        fast = fast_nist_tokens(body, j + 1)
        if fast is not None:
            comps, args, end = fast
        else:
            comps, end = nist_tokens(body, j + 1, tag, name)
            args = ()
        if end != len(body):
            raise ParseError("BAD CHARACTER AFTER COMMAND END", CODE_CMD, tag=tag, name=name)
        _check_tag_kind(tag, name)
        check_command(name, comps, tag)
        if fast is None:
            args = tree_from_tokens(comps, tag, name)
        return Command(tag, name, args)
    reader = Reader(body, tag, name, groups=False)
    args, end = reader.arglist(j + 1, ")")
    if end != len(body):
        raise ParseError("BAD CHARACTER AFTER COMMAND END", CODE_CMD, tag=tag, name=name)
    _check_tag_kind(tag, name)
    return Command(tag, name, args)


def _check_tag_kind(tag: str, name: str) -> None:
    if is_event_name(name):
        if tag[0] != "E":
            raise ParseError("EVENT COMMAND MUST HAVE EVENT TAG", CODE_TAG, tag=tag, name=name)
    elif tag[0] == "E":
        raise ParseError("NON EVENT COMMAND MUST NOT HAVE EVENT TAG", CODE_TAG, tag=tag, name=name)


def parse_response(line: str, *, strict: bool = False) -> Response:
    """Parse a server line (``&``, ``#``, ``!`` or ``%``).

    Parameters
    ----------
    line : str
        The line, optionally ending in CR LF.
    strict : bool
        ``True``: reject what NIST's response parser rejects (error texts and
        severities other than the table's, codes outside the 1.4 table,
        ``E0000`` with ``&``/``%``, data items outside the 1.4 shapes, a
        missing space at column 8 ...).  ``False``: the grammar only, for
        talking to real servers (any code, text and severity digit, a ``#``
        without its column-8 space, tag ``00000`` of 2.x servers, unquoted F3).

    Raises
    ------
    ParseError
        For a malformed line (``.code`` an I++ error number, ``.tag`` the tag
        when readable).
    """
    line = strip_crlf(line)
    tag0 = line[:5] if len(line) >= 5 else None
    check_chars(line, tag0)
    tag = read_tag(line, response=True)
    if strict and tag == "00000":
        raise ParseError("TAG NUMBER OUT OF RANGE FOR COMMAND TAG", CODE_TAG)
    if len(line) < 7 or line[6] not in KINDS:
        raise ParseError("BAD SEVENTH CHARACTER IN RESPONSE", CODE_PROTO, tag=tag)
    kind = line[6]
    rest = line[7:]
    if kind in (ACK, DONE):
        if rest and (strict or rest.strip(" ")):
            raise ParseError("BAD CHARACTER AFTER RESPONSE END", CODE_PROTO, tag=tag)
        if strict and tag == EVENT_TAG:
            raise ParseError("ZERO TAG MUST BE SERVER INITIATED RESPONSE", CODE_PROTO, tag=tag)
        return Response(tag, kind)
    if rest[:1] == " ":
        rest = rest[1:]
    elif strict or not rest:
        raise ParseError("SPACE MISSING AT EIGHTH CHARACTER OF RESPONSE", CODE_PROTO, tag=tag)
    body = unspace(rest, tag, trailing_ok=True)
    reader = Reader(body, tag, None, groups=True)
    items, _ = reader.arglist(0, "")
    if kind == ERROR:
        return Response(tag, kind, error_record(items, tag, strict))
    if not items:
        raise ParseError("BAD RESPONSE ITEMS", CODE_ARGS, tag=tag)
    if strict:
        reason = check_data(items, tag)
        if reason:
            raise ParseError(reason, CODE_ARGS, tag=tag)
    return Response(tag, kind, items)


