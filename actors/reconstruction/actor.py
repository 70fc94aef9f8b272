"""The reconstruction actor: the post-flight count of a flight from its own log.

It runs in the post-flight graph, once the flight graph has stopped and the recorder has closed the
log: the count (`post_flight.count_log`, the same as `canopy count LOG`) runs in a child process at the
lowest priority, never on the event loop, and its outputs go beside the log. It then sends the final
`FruitCount` (with the log's and count.json's paths) and is done.
"""

from __future__ import annotations

from pathlib import Path

from actors.messages import Event, FruitCount
from actors.reconstruction.count import CountConfig, CountError
from actors.reconstruction.flight_data import TreeRef
from actors.reconstruction.post_flight import count_dir_for, count_log_niced
from runtime import Actor, Output


class ReconstructionActor(Actor):
    count = Output(FruitCount, "the final count, once per flight")
    events = Output(Event, "the count made, or why it could not be")

    def __init__(
        self,
        name: str,
        log_path: str | Path,
        trees: list[TreeRef],
        config: CountConfig | None = None,
        out_dir: str | Path | None = None,
        niceness: int = 19,
    ) -> None:
        super().__init__(name)
        self.log_path = Path(log_path)
        self.trees = list(trees)
        self.config = config or CountConfig()
        self.out_dir = Path(out_dir) if out_dir is not None else count_dir_for(self.log_path)
        self.niceness = niceness
        self.result = None
        self.error = ""
        self.done = False

    async def run(self) -> None:
        try:
            self.result = await self.clock.run_blocking(
                count_log_niced, self.log_path, self.trees, self.out_dir, self.config, self.niceness
            )
        # RuntimeError: the child died; ImportError: no pycolmap on this machine
        except (CountError, RuntimeError, ValueError, OSError, ImportError) as exc:
            self.error = f"count of {self.log_path} failed: {exc}"
            await self.events.send(Event(self.clock.now_ns(), self.name, "count_failed", self.error, "error"))
        else:
            r = self.result
            text = f"counted {r.count} fruit from {r.frames} frames of {r.log}; {r.count_json}"
            await self.events.send(Event(self.clock.now_ns(), self.name, "count", text, "info"))
            await self.count.send(
                FruitCount(self.clock.now_ns(), r.count, dict(r.per_tree), True, r.log, r.count_json)
            )
        self.done = True
