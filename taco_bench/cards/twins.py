"""Stages that are one stage: the MTRL protocol whose training stage is a transfer's
source stage.

The MTRL stage of ``mtrl-mt10`` and the source stage of ``transfer-mt10`` train the
same method card on the same task set with the same values, and a seed's stage draws
its seeds from the seed alone (``cards/seeding.py``): the two are one computation.
So a transfer takes that MTRL run as its source (running it as the MTRL protocol's own
run when it is missing), and a sweep plans one node for both. Only without ``--set``:
a command line's overrides are stated for one protocol, not for its twin.
"""

from __future__ import annotations

from taco_bench.cards.methods import MethodCard
from taco_bench.cards.overrides import Overrides, method_card_for
from taco_bench.cards.protocols import ProtocolCard, load_protocol, protocol_names
from taco_bench.cards.schema import to_plain


def mtrl_twin(transfer: ProtocolCard, source_set: str, budget: str, method_card: MethodCard,
              overrides: Overrides) -> ProtocolCard | None:
    """The MTRL protocol whose ``budget`` trains ``method_card`` on ``source_set`` exactly
    as ``transfer``'s source stage does, or None (none does, or overrides are given)."""
    if overrides or transfer.kind != "transfer":
        return None
    stage = transfer.budget(budget).source
    card = method_card_for(method_card, stage, overrides,
                           transfer.stage_origin(budget, "source"))
    for name in protocol_names():
        twin = load_protocol(name)
        if twin.kind != "mtrl" or twin.task_set != source_set:
            continue
        twin_stage = twin.budget(budget).train
        twin_card = method_card_for(method_card, twin_stage, overrides,
                                    twin.stage_origin(budget, "train"))
        if to_plain(twin_stage) == to_plain(stage) and twin_card.hash == card.hash:
            return twin
    return None
