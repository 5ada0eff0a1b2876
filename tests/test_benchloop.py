"""`bench loop`'s subscriber counts what the daemon's framing delivers (stagehil.workflows.benchloop).

The publisher frames with ``telemetry.encode_telemetry`` and the subscriber decodes with
``telemetry.decode_telemetry``; these feed the subscriber's counting frames by hand, no
sockets (the real run is in tests/test_loop.py).
"""

from __future__ import annotations

import numpy as np

from stagehil.wire import telemetry
from stagehil.workflows.benchloop import TOPIC_END, TOPIC_HELLO, _count_batch

FIELDS = ["t", "k", "y_um"]
DT = 1e-4


def _batch(seq: int, k0: int, n: int) -> list:
    k = np.arange(k0, k0 + n, dtype=float)
    rows = np.column_stack((k * DT, k, np.sin(k)))
    return [bytes(memoryview(f)) for f in telemetry.encode_telemetry(seq, k0, DT, k0 * DT, FIELDS, rows)]


def _counts() -> dict:
    return {"received_rows": 0, "batches": 0, "seq_gaps": 0, "missing_rows": 0, "malformed": 0}


def _feed(messages) -> dict:
    counts, prev = _counts(), None
    for frames in messages:
        prev = _count_batch(counts, prev, frames)
    return counts


def test_contiguous_batches_count_every_row_and_no_gap():
    c = _feed([_batch(0, 0, 10), _batch(1, 10, 5), _batch(2, 15, 7)])
    assert c == {"received_rows": 22, "batches": 3, "seq_gaps": 0, "missing_rows": 0, "malformed": 0}


def test_a_lost_batch_is_a_seq_gap_and_its_rows_are_missing():
    c = _feed([_batch(0, 0, 10), _batch(2, 20, 10)])  # batch 1 (rows 10..19) lost on the way
    assert (c["seq_gaps"], c["missing_rows"], c["received_rows"]) == (1, 10, 20)


def test_rows_the_publisher_could_not_drain_are_missing_without_a_seq_gap():
    c = _feed([_batch(0, 0, 10), _batch(1, 15, 10)])  # rows 10..14 overwritten in the ring
    assert (c["seq_gaps"], c["missing_rows"]) == (0, 5)


def test_rows_before_the_first_batch_received_are_missing():
    assert _feed([_batch(0, 3, 10)])["missing_rows"] == 3


def test_a_batch_the_protocol_refuses_is_malformed_and_not_counted():
    good = _batch(0, 0, 10)
    short_payload = [good[0], good[1], good[2][:-8]]
    c = _feed([good, short_payload, _batch(1, 10, 10)])
    assert c == {"received_rows": 20, "batches": 2, "seq_gaps": 0, "missing_rows": 0, "malformed": 1}


def test_a_restarted_publisher_is_malformed_and_counting_starts_over():
    run = [_batch(0, 0, 10), _batch(1, 10, 10)]
    c = _feed(run + run)  # seq and k0 go back to 0 after the second batch
    assert c == {"received_rows": 40, "batches": 4, "seq_gaps": 0, "missing_rows": 0, "malformed": 1}


def test_the_bench_control_topics_are_not_telemetry_topics():
    # A subscription to b"tel" delivers them (prefix match), so they must differ from the
    # protocol's own topics and be told apart by frame 0.
    assert TOPIC_HELLO.startswith(telemetry.TOPIC_TEL) and TOPIC_END.startswith(telemetry.TOPIC_TEL)
    assert len({TOPIC_HELLO, TOPIC_END, telemetry.TOPIC_TEL, telemetry.TOPIC_TEL_JSON}) == 4
