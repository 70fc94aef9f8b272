"""`canopy ground`'s terminal UI (Textual): every vehicle in a table, a key per command.

Keys: ``s`` start, ``p`` pause, ``r`` resume, ``h`` return home, ``l`` land (return and land ask
for a confirmation first), ``q`` quit. A command goes to the vehicle under the table's cursor. The
log below the table shows each command as it is sent and the vehicle's acknowledgement: accepted,
or refused with the vehicle's reason (or that none came in time).
"""

from __future__ import annotations

import time

from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Vertical
from textual.content import Content
from textual.screen import ModalScreen
from textual.widgets import DataTable, Footer, Header, Label, Log, Static

from canopy.ground.link import Broker, GroundLink, LinkDown, LoginRefused
from canopy.ground.view import COLUMNS, GroundView, ack_text, count_text, per_tree_text

CONFIRM = ("land", "return")  # commands that end the mission: asked twice


class Confirm(ModalScreen[bool]):
    """``Land v1? y / n``: dismissed with True on ``y``, False on ``n`` or Escape."""

    BINDINGS = [
        Binding("y", "answer(True)", "yes"),
        Binding("n", "answer(False)", "no"),
        Binding("escape", "answer(False)", "no", show=False),
    ]
    DEFAULT_CSS = """
    Confirm { align: center middle; }
    Confirm > Vertical { width: auto; height: auto; border: thick $warning; padding: 1 2; }
    """

    def __init__(self, question: str) -> None:
        super().__init__()
        self.question = question

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Label(self.question, id="question")
            yield Label("y = yes, n = no")

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)


class GroundApp(App):
    TITLE = "canopy ground"
    BINDINGS = [
        Binding("s", "command('start')", "start"),
        Binding("p", "command('pause')", "pause"),
        Binding("r", "command('resume')", "resume"),
        Binding("h", "command('return')", "return home"),
        Binding("l", "command('land')", "land"),
        Binding("q", "quit", "quit"),
    ]
    DEFAULT_CSS = """
    #vehicles { height: auto; max-height: 50%; }
    #detail { height: auto; padding: 0 1; }
    #log { height: 1fr; border-top: solid $primary; }
    """

    def __init__(
        self, broker: Broker, token: str | None, only: set[str] | None = None, ack_timeout_s: float = 10.0
    ) -> None:
        super().__init__()
        self.view = GroundView(only)
        self.link = GroundLink(broker, self.view, token, on_link=self._on_link)
        self.ack_timeout_s = ack_timeout_s
        self.acks: list[str] = []  # every ack line the log showed, for scripts reading the app

    def compose(self) -> ComposeResult:
        # kept as attributes: `query_one` looks at the screen on top, which is the confirmation when asked
        self.table = DataTable(id="vehicles", cursor_type="row", zebra_stripes=True)
        self.detail = Static("no vehicle yet", id="detail")
        self.log_view = Log(id="log", max_lines=500)
        yield Header()
        yield self.table
        yield self.detail
        yield self.log_view
        yield Footer()

    def on_mount(self) -> None:
        table = self.table
        for col in COLUMNS:
            table.add_column(col, key=col)
        self.sub_title = f"{self.link.broker}: connecting"
        self.run_worker(self._run_link(), name="mqtt", exit_on_error=False)
        self.set_interval(0.25, self._refresh)  # the view changes at the vehicles' rates: redraw at 4 Hz
        if not self.link.token:
            self._say("no command token (CANOPY_COMMAND_TOKEN or --token-file): watching only")

    async def _run_link(self) -> None:
        try:
            await self.link.run()
        except LoginRefused as exc:
            self.sub_title = f"{self.link.broker}: login refused"
            self._say(str(exc))
        except Exception as exc:  # noqa: BLE001 - the operator must see why the view went still
            self.sub_title = f"{self.link.broker}: link stopped"
            self._say(f"the MQTT link stopped: {type(exc).__name__}: {exc}")

    def _on_link(self, up: bool, text: str) -> None:
        self.sub_title = f"{self.link.broker}: {'connected' if up else 'disconnected'}"
        self._say(text)

    def _say(self, line: str) -> None:
        self.log_view.write_line(f"{time.strftime('%H:%M:%S')} {line}")

    def _refresh(self) -> None:
        table = self.table
        have = {k.value for k in table.rows}
        for vid in sorted(self.view.vehicles):
            row = GroundView.row(self.view.vehicles[vid])
            if vid not in have:
                table.add_row(*row, key=vid)
            else:
                for col, cell in zip(COLUMNS, row):
                    table.update_cell(vid, col, cell)
        vid = self.selected()
        if vid is not None:
            v = self.view.vehicles[vid]
            text = (
                f"{vid}: count {count_text(v)}; per tree {per_tree_text(v.final_count or v.live_count)}; "
                f"last ack {ack_text(v.last_ack)}"
            )
            self.detail.update(Content(text))  # the vehicle's text, not markup

    def selected(self) -> str | None:
        """The vehicle under the cursor (the only one, when there is one)."""
        table = self.table
        if table.row_count == 0:
            return None
        key, _ = table.coordinate_to_cell_key(table.cursor_coordinate)
        return key.value

    def action_command(self, action: str) -> None:
        vid = self.selected()
        if vid is None:
            self._say(f"{action}: no vehicle to send it to yet")
            return
        if action in CONFIRM:

            def answered(yes: bool | None) -> None:
                if yes:
                    self._send(vid, action)
                else:
                    self._say(f"{action} for {vid}: cancelled")

            self.push_screen(Confirm(f"{action.capitalize()} {vid}?"), answered)
        else:
            self._send(vid, action)

    def _send(self, vid: str, action: str) -> None:
        self.run_worker(self._send_and_wait(vid, action), name=f"{action}:{vid}", group="commands")

    async def _send_and_wait(self, vid: str, action: str) -> None:
        try:
            request_id = await self.link.send(vid, action)
        except (ValueError, LinkDown) as exc:
            self._say(f"{action} for {vid} not sent: {exc}")
            return
        self._say(f"{action} sent to {vid} ({request_id})")
        ack = await self.link.wait_ack(request_id, self.ack_timeout_s)
        if ack is None:
            line = f"{vid}: no acknowledgement of {action} within {self.ack_timeout_s:g} s"
        else:
            line = f"{vid}: {ack_text(ack)}"
        self.acks.append(line)
        self._say(line)
