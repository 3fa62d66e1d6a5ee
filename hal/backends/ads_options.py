"""The ``settle hal ads`` command-line options, apart from the driver so that building the node's
parser does not load the ADS client library for the other backends."""

from __future__ import annotations

import argparse

from hal.backends import ads_contract as ct

__all__ = ["add_arguments"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``settle hal ads`` options on the node's parser."""
    g = parser.add_argument_group("ads backend")
    g.add_argument("--target", default=f"127.0.0.1:{ct.TCP_PORT}", help="PLC host[:tcp port]")
    g.add_argument("--ams-net-id", default="", help="target AMS Net ID (default <host>.1.1)")
    g.add_argument("--ams-port", type=int, default=ct.ADS_PORT, help="target AMS port (851)")
    g.add_argument("--local-net-id", default=None, help="this host's AMS Net ID (route at PLC)")
    g.add_argument("--ads-timeout-ms", type=int, default=1000, help="per ADS request (ms)")
