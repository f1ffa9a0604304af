"""scenarios.links: the one HOST:PORT parser and its argparse types."""

from __future__ import annotations

import argparse
import re

import pytest

from scenarios.links import (
    address_arg,
    listen_arg,
    parse_host_port,
    parse_port,
    port_arg,
)


def test_parse_host_port_accepts_names_ipv4_and_bracketed_ipv6() -> None:
    assert parse_host_port("0.0.0.0:14550") == ("0.0.0.0", 14550)
    assert parse_host_port("gcs.local:1") == ("gcs.local", 1)
    assert parse_host_port("[::1]:65535") == ("::1", 65535)


@pytest.mark.parametrize(("text", "needle"), [
    ("14550", "HOST:PORT"),
    (":14550", "HOST:PORT"),
    ("host:", "integer"),
    ("h:x", "integer"),
    ("h:99999", "1..65535"),
    ("h:0", "1..65535"),
    ("::1:14550", "HOST:PORT"),  # IPv6 needs brackets, else the port is ambiguous
])
def test_parse_host_port_names_the_problem(text: str, needle: str) -> None:
    with pytest.raises(ValueError, match=re.escape(needle)) as info:
        parse_host_port(text)
    assert repr(text) in str(info.value)


def test_port_zero_only_for_addresses_to_bind() -> None:
    assert parse_host_port("127.0.0.1:0", allow_any=True) == ("127.0.0.1", 0)
    assert parse_port("0", allow_any=True) == 0
    with pytest.raises(ValueError, match=re.escape("0..65535")):
        parse_port("-1", allow_any=True)


def test_argparse_types_keep_the_reason_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="t")
    parser.add_argument("--gcs", type=address_arg)
    parser.add_argument("--listen", type=listen_arg)
    parser.add_argument("--port", type=port_arg)
    args = parser.parse_args(["--gcs", "10.0.0.2:14550", "--listen", "0.0.0.0:0", "--port", "9"])
    assert (args.gcs, args.listen, args.port) == (("10.0.0.2", 14550), ("0.0.0.0", 0), 9)
    for argv, needle in ((["--gcs", "h:0"], "port 0 out of range 1..65535"),
                         (["--listen", "nope"], "expected HOST:PORT"),
                         (["--port", "70000"], "port 70000 out of range")):
        with pytest.raises(SystemExit) as info:
            parser.parse_args(argv)
        assert info.value.code == 2
        err = capsys.readouterr().err
        assert argv[0] in err and needle in err
