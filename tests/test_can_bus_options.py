"""`can.Bus(interface="can_emulator", ...)` with a bad ``bitrate`` or ``tx_queue_len`` is
refused with an error naming the option, before any bus server is started: a negative bitrate
used to auto-start a server that died ("could not start the bus server ...; see <log>"), a text
one gave "invalid literal for int()", and ``tx_queue_len=0`` silently became the server's 10."""
from __future__ import annotations

import can
import pytest


@pytest.mark.parametrize("kwargs, words", [
    (dict(bitrate=-5), "bitrate -5: 1000 .. 1000000"),
    (dict(bitrate="abc"), "bitrate 'abc': a whole number"),
    (dict(bitrate=2_000_000), "bitrate 2000000: 1000 .. 1000000"),
    (dict(bitrate=500_000.5), "bitrate 500000.5: a whole number"),
    (dict(bitrate=True), "bitrate True: a whole number"),
    (dict(tx_queue_len=0), "tx_queue_len 0: 1 .. 65536"),
    (dict(tx_queue_len="ten"), "tx_queue_len 'ten': a whole number"),
], ids=["negative", "text", "above-1M", "fraction", "bool", "queue-0", "queue-text"])
def test_bad_option_named_before_a_server_starts(tmp_path, kwargs, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(".", r"\.")):
        can.Bus(interface="can_emulator", channel="opts", socket_dir=str(tmp_path), **kwargs)
    assert not list(tmp_path.iterdir()), "a server was started (or its log written)"


def test_good_values_as_config_files_give_them(tmp_path):
    bus = can.Bus(interface="can_emulator", channel="opts", socket_dir=str(tmp_path),
                  bitrate="500000", tx_queue_len="4", idle_exit=0.2)
    try:
        assert bus.bitrate == 500_000 and bus.tx_queue_len == 4
    finally:
        bus.shutdown()
