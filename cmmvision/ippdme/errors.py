"""The I++ DME error table: number -> (default severity class, exact text).

Source: I++ DME specification 1.4.3, section 8.2 (see ``docs/ippdme.md``),
plus the additions of 2.x as implemented by pyippdme (``ERRORS_2X``).  Peers
compare the texts literally, so they are kept exactly as the table has them.

Severity classes [S 8.1]: 0 info, 1 warning (neither disturbs pending
commands), 2 error the client can repair, 3 error needing user action,
9 fatal server error.  Classes >= 2 put a server into its error state until
``ClearAllErrors()``.

Ranges: 0000-4999 I++ DME, 5000-5999 optical (OSIS), 8000-8999 free for
server-defined errors (the guard's refusals live here), 9000-9999 free for
client-defined errors.
"""

from __future__ import annotations

from typing import Final

#: 1.4.3 table (section 8.2): code -> (default severity, exact text).
ERRORS_143: Final[dict[int, tuple[int, str]]] = {
    0: (0, "Buffer full"),
    1: (2, "Illegal tag"),
    2: (2, "No space at pos. 6"),
    3: (2, "Reserved"),
    4: (2, "Reserved"),
    5: (2, "Reserved"),
    6: (2, "Transaction aborted (Use ClearAllErrors To Continue)"),
    7: (3, "Illegal character"),
    8: (3, "Protocol error"),
    500: (3, "Emergency stop"),
    501: (3, "Unsupported command"),
    502: (3, "Incorrect arguments"),
    503: (9, "Controller communications failure"),
    504: (1, "Argument out of range"),
    505: (3, "Argument not recognized"),
    506: (3, "Argument not supported"),
    507: (3, "Illegal command"),
    508: (3, "Bad context"),
    509: (3, "Bad argument"),
    510: (3, "Bad property"),
    511: (3, "Error processing method"),
    512: (1, "No daemons are active"),
    513: (2, "Daemon does not exist"),
    514: (2, "Use ClearAllErrors to continue"),
    515: (2, "Daemon already exists"),
    1000: (3, "Machine in error state"),
    1001: (2, "Illegal touch"),
    1002: (9, "Axis does not exist"),
    1003: (2, "No touch"),
    1004: (9, "Number of angles not supported on current device"),
    1005: (3, "Error during home"),
    1006: (2, "Surface not found"),
    1007: (3, "Theta out of range"),
    1008: (3, "Target position out of machine volume"),
    1009: (3, "Air pressure out of range"),
    1010: (2, "Vector has no norm"),
    1011: (2, "Unable to move"),
    1012: (2, "Bad lock combinations"),
    1500: (3, "Failed to re-seat head"),
    1501: (3, "Probe not armed"),
    1502: (3, "Tool not found"),
    1503: (3, "Tool not defined"),
    2000: (3, "Tool not calibrated"),
    2001: (2, "Head error excessive force"),
    2002: (3, "Type of probe does not allow this operation"),
    2500: (3, "Machine limit encountered [Move Out Of Limits]"),
    2501: (3, "Axis not active"),
    2502: (3, "Axis position error"),
    2503: (9, "Scale read head failure"),
    2504: (3, "Collision"),
    2505: (2, "Specified angle out of range"),
    2506: (2, "Part not aligned"),
}

#: 2.x additions (pyippdme ``protocol/errors.py``), class as there.
ERRORS_2X: Final[dict[int, tuple[int, str]]] = {
    1013: (3, "Coordinate system not found"),
    1014: (2, "Failed to set value due to active internal correction"),
    1504: (3, "Collection not found"),
    1505: (2, "Tool not alignable"),
    1506: (1, "Tool property not applicable"),
    1507: (3, "Tool not alignable to given orientation"),
    2003: (3, "Raw data of Acquisition not available"),
    2004: (3, "No shared memory space available"),
    2005: (3, "File not found"),
    5000: (2, "Wrong data format"),
    5001: (2, "Port not available"),
}

#: Other spellings seen from real peers, accepted on input even in strict mode:
#: NIST's suite (parser and server) writes 0006 with a lower-case "to".
TEXT_ALIASES: Final[dict[int, tuple[str, ...]]] = {
    6: ("Transaction aborted (Use ClearAllErrors to Continue)",),
}

#: Every known code: 1.4.3 plus 2.x.
ERRORS: Final[dict[int, tuple[int, str]]] = {**ERRORS_143, **ERRORS_2X}

#: Severity classes allowed by the spec.
SEVERITIES: Final[frozenset[int]] = frozenset({0, 1, 2, 3, 9})


def error_text(code: int) -> str:
    """The exact table text of error ``code``.

    Raises
    ------
    KeyError
        If ``code`` is not in the 1.4.3 or 2.x table (e.g. a server-defined
        8000-range code, whose text the server chooses).
    """
    return ERRORS[int(code)][1]


def default_severity(code: int) -> int:
    """The table's default severity class of error ``code``.

    Raises
    ------
    KeyError
        If ``code`` is not in the table.
    """
    return ERRORS[int(code)][0]


def is_table_code(code: int, *, include_2x: bool = True) -> bool:
    """Whether ``code`` is a table error (1.4.3, and 2.x when ``include_2x``)."""
    return int(code) in (ERRORS if include_2x else ERRORS_143)


def needs_clear(severity: int) -> bool:
    """Whether an error of this class puts the server into its error state (class >= 2)."""
    return int(severity) >= 2
