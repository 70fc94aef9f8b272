"""runtime.bytelink: the in-memory link under the sim clock, and real pty (pyserial) and UDP round trips."""

import asyncio

import pytest

from runtime import Actor, Graph, SimClock, WallClock
from runtime.bytelink import MemoryLink, PtyLink, SerialLink, UdpLink, parse_host_port


class Pinger(Actor):
    """Writes a numbered line every 10 ms and records when each echo came back."""

    def __init__(self, name, link, count):
        super().__init__(name)
        self.link, self.count, self.echoes = link, count, []

    async def run(self):
        buf = b""
        for i in range(self.count):
            self.link.write(b"ping %d\n" % i)
            while b"\n" not in buf:
                buf += await self.link.read()
            line, _, buf = buf.partition(b"\n")
            self.echoes.append((self.clock.now_ns(), line))
            await self.clock.sleep(10_000_000)
        self.link.close()


class Echo(Actor):
    """Echoes everything back 3 ms after it arrives, until the link closes."""

    def __init__(self, name, link):
        super().__init__(name)
        self.link = link
        self.seen_eof = False

    async def run(self):
        while True:
            data = await self.link.read()
            if not data:
                self.seen_eof = True
                return
            await self.clock.sleep(3_000_000)
            self.link.write(data.replace(b"ping", b"pong"))


def _run_memory(seed=0):
    clock = SimClock()
    a, b = MemoryLink.pair(clock)
    g = Graph("bytes")
    pinger = g.add(Pinger("pinger", a, 20))
    echo = g.add(Echo("echo", b))
    result = asyncio.run(g.run(clock, seed=seed, duration_s=5.0))
    return pinger, echo, result, a, b


def test_memory_link_parks_on_the_sim_clock():
    pinger, echo, result, a, b = _run_memory()
    assert [line for _, line in pinger.echoes] == [b"pong %d" % i for i in range(20)]
    # each round trip costs exactly the echo's 3 ms, then the pinger sleeps 10 ms
    assert [t for t, _ in pinger.echoes] == [3_000_000 + i * 13_000_000 for i in range(20)]
    assert echo.seen_eof
    assert a.stats.bytes_out == b.stats.bytes_in == sum(len(b"ping %d\n" % i) for i in range(20))
    assert result.end_ns < 5_000_000_000  # the sources finished; time did not run to the end


def test_memory_link_capacity_and_closed_writes_are_counted():
    clock = SimClock()
    a, b = MemoryLink.pair(clock, capacity_bytes=10)
    a.write(b"12345678")
    a.write(b"abcdef")  # would overflow the reader's 10 bytes: dropped whole
    assert b.read_nowait() == b"12345678" and b.stats.bytes_dropped == 6
    b.close()
    a.write(b"late")
    assert a.stats.bytes_dropped == 4 and a.closed


def test_pty_round_trip_through_pyserial():
    async def main():
        pty = await PtyLink.open()
        ser = await SerialLink.open(pty.slave_path, baudrate=115200)
        payload = bytes(range(256)) * 4  # binary, including CR, LF, XON/XOFF and NUL
        pty.write(payload)
        got = b""
        while len(got) < len(payload):
            got += await asyncio.wait_for(ser.read(), 5)
        ser.write(payload[::-1])
        back = b""
        while len(back) < len(payload):
            back += await asyncio.wait_for(pty.read(), 5)
        ser.close()
        pty.close()
        return got, back, payload

    got, back, payload = asyncio.run(main())
    assert got == payload and back == payload[::-1]


def test_udp_round_trip_replies_to_the_sender_the_reader_offers():
    async def main():
        server = await UdpLink.open(local=("127.0.0.1", 0))
        client = await UdpLink.open(remote=server.local_address)
        server.write(b"nobody yet")  # no peer known: dropped and counted
        client.write(b"hello")
        client.write(b"again")
        chunks = []
        while len(chunks) < 2:
            chunks += await asyncio.wait_for(server.read_chunks(), 5)
        server.write(b"not yet")  # a datagram alone does not choose the peer: the reader does
        server.offer_peer(chunks[0].sender)
        server.write(b"world")
        back = await asyncio.wait_for(client.read(), 5)
        dropped = server.stats.bytes_dropped
        server.close()
        client.close()
        eof = await server.read_chunks()
        return chunks, ("127.0.0.1", client.local_address[1]), back, dropped, eof

    chunks, client_addr, back, dropped, eof = asyncio.run(main())
    assert [(c.data, c.sender, c.whole) for c in chunks] == [
        (b"hello", client_addr, True),
        (b"again", client_addr, True),
    ]
    assert (back, dropped, eof) == (b"world", len(b"nobody yet") + len(b"not yet"), [])


def test_udp_peer_policies():
    """ "first" locks to the first sender offered and refuses the others' datagrams; "latest" follows."""

    async def main(policy):
        server = await UdpLink.open(local=("127.0.0.1", 0), peer_policy=policy)
        a = await UdpLink.open(remote=server.local_address)
        b = await UdpLink.open(remote=server.local_address)
        a.write(b"a1")
        first = await asyncio.wait_for(server.read_chunks(), 5)
        server.offer_peer(first[0].sender)
        b.write(b"b1")
        await asyncio.sleep(0.2)
        heard = server.read_chunks_nowait()
        for c in heard:
            server.offer_peer(c.sender)
        server.write(b"reply")
        await asyncio.sleep(0.2)
        got = (a.read_nowait(), b.read_nowait(), [c.data for c in heard], server.stats.datagrams_refused)
        for link in (server, a, b):
            link.close()
        return got

    assert asyncio.run(main("first")) == (b"reply", b"", [], 1)
    assert asyncio.run(main("latest")) == (b"", b"reply", [b"b1"], 0)
    with pytest.raises(ValueError, match="peer policy"):
        UdpLink(peer_policy="any")


def test_stream_links_read_one_chunk_without_a_sender():
    clock = SimClock()
    a, b = MemoryLink.pair(clock)
    a.write(b"ab")
    a.write(b"cd")
    assert [(c.data, c.sender, c.whole) for c in b.read_chunks_nowait()] == [(b"abcd", None, False)]
    assert b.read_chunks_nowait() == []


def test_wall_clock_memory_link():
    async def main():
        clock = WallClock()
        a, b = MemoryLink.pair(clock)
        reader = asyncio.create_task(b.read())
        await asyncio.sleep(0)
        a.write(b"x")
        return await asyncio.wait_for(reader, 2)

    assert asyncio.run(main()) == b"x"


def test_parse_host_port():
    assert parse_host_port("127.0.0.1:14540") == ("127.0.0.1", 14540)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_host_port("14540")
    with pytest.raises(ValueError, match="integer"):
        parse_host_port("host:abc")
