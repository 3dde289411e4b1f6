"""I++ DME wire grammar: parse and format every line kind.  No I/O.

A line is one of

* a client **command**: ``TTTTT Name(arg, ...)`` with a command tag (5 digits,
  not ``00000``) or, for names ending in upper-case ``E``, an event tag
  (``E`` + 4 digits, not ``E0000``);
* a server **response**: ``TTTTT &`` (ack), ``TTTTT # data``, ``TTTTT ! Error(...)``
  and ``TTTTT %`` (transaction complete); unsolicited events use ``E0000``
  with ``#`` or ``!`` only.

Lines are given without their CR LF (one trailing CR LF is tolerated and
stripped).  See ``docs/ippdme.md`` and the 1.4.3 grammar [S 6.1.4.2].

Two modes
---------
``strict=True`` (default for commands)
    Exactly what NIST's I++ DME test suite parsers accept, with the I++ error
    number NIST assigns to each fault (0502 shape/count, 0509 bad value,
    0507 unknown command or trailing text, 0001/0002 tag faults, 1007 theta).
    Commands: the 55 commands of I++ DME 1.4 with their argument rules.
    Responses: NIST's response parser rules (error text exactly the table
    text, severity the table default, data items of the 1.4 shapes ...).
``strict=False`` (default for responses)
    The grammar only: any command name (2.x and vendor commands such as
    ``XX.Name``), any nesting, any error code and text, ``#`` without the
    space at column 8, unquoted error method names.  For a client or a proxy
    talking to real servers, which compare error *numbers*, not texts.

Modules (pyippdme's split of a wire grammar with no I/O, with NIST's rules
kept apart from the grammar they restrict):

:mod:`~cmmvision.ippdme.protocol.syntax`
    The syntax tree: typed nodes (:class:`Number`, :class:`String`,
    :class:`EventTag`, :class:`Name`; :class:`Command`, :class:`Response`,
    :class:`Error`), :class:`ParseError`, constants and constructors.
:mod:`~cmmvision.ippdme.protocol.scanner`
    Characters, tags, spaces and literals (numbers validated character by
    character per the grammar before :func:`float` sees them); NIST's flat
    token list of a strict command; the lenient recursive descent.
:mod:`~cmmvision.ippdme.protocol.nist`
    NIST's rules: one per 1.4 command over its tokens, the error record, the
    shapes of ``#`` data.
:mod:`~cmmvision.ippdme.protocol.formatter`
    The canonical wire form of every node.
:mod:`~cmmvision.ippdme.protocol.parser`
    :func:`parse_command` and :func:`parse_response`.

This package re-exports the public names of all five; import from here.
"""

from cmmvision.ippdme.protocol.formatter import (
    format_arg,
    format_args,
    format_command,
    format_number,
    format_response,
)
from cmmvision.ippdme.protocol.parser import parse_command, parse_response
from cmmvision.ippdme.protocol.scanner import parse_number
from cmmvision.ippdme.protocol.syntax import (
    ACK,
    COMMANDS_14,
    DATA,
    DONE,
    ERROR,
    EVENT_TAG,
    KINDS,
    MOVING_COMMANDS,
    Arg,
    Command,
    Error,
    EventTag,
    Name,
    Number,
    ParseError,
    Payload,
    Response,
    String,
    axes,
    check_tag,
    enum,
    is_event_name,
    number,
    prop,
    string,
)

__all__ = [
    "ACK", "DATA", "DONE", "ERROR", "KINDS", "EVENT_TAG", "MOVING_COMMANDS",
    "COMMANDS_14", "Number", "String", "EventTag", "Name", "Arg", "Command", "Error",
    "Response", "Payload", "ParseError", "parse_command", "parse_response", "parse_number",
    "format_number", "format_arg", "format_args", "format_command", "format_response",
    "is_event_name", "check_tag", "number", "string", "prop", "enum", "axes",
]
