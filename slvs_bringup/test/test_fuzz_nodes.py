"""Fuzz every node input with malformed messages (short, seeded pass; issue 17).

After each burst of one mutation kind the node must be alive, still handle a valid input
correctly, and the safety property must hold (no non-zero Twist from invalid, NaN, stale
or future-stamped features; no EGM motion from a NaN/inf Twist or a foreign datagram).
The long run (>= 1000 inputs per node input) is `./slvs bench fuzz`.
"""

import pytest
from slvs_bringup import fuzz

pytestmark = pytest.mark.process

PER_KIND = 8


@pytest.mark.parametrize('make', [fuzz.DecoderFrames, fuzz.ExtractorInputs, fuzz.ServoInputs,
                                  fuzz.EgmBridgeInputs, fuzz.SimCameraTwist],
                         ids=lambda c: c.__name__)
def test_node_survives_every_mutation_kind_and_stays_safe(make):
    rows = fuzz.run_target(make(), PER_KIND, seed=17)
    print('\n' + fuzz.format_table(rows))
    bad = [r for r in rows if r.crashes or r.hangs or r.unsafe or not r.recovered]
    assert not bad, '\n'.join(f'{r.node} {r.kind}: crashes {r.crashes} hangs {r.hangs} '
                              f'unsafe {r.unsafe}\n{r.detail}' for r in bad)
    assert all(r.inputs >= PER_KIND for r in rows)
