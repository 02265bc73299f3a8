"""The two failure kinds every command distinguishes (exit codes of the CLI contract).

UserError: bad input or usage -> exit 2, one sentence naming the file, node or value.
CheckFailed: the work ran but a verification or check did not pass -> exit 1.
Library code raises these; only edgevio.cli turns them into exit codes.
"""


class UserError(Exception):
    """Bad input: the message is one sentence that names the file, node or value at fault."""

    exit_code = 2


class CheckFailed(Exception):
    """A verification or check ran and failed (e.g. firmware bytes differ)."""

    exit_code = 1
