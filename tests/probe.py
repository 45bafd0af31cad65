"""A listener that keeps every call it is given, in order: the test probe of the listener protocol."""

from bench.listener import Listener


class Probe(Listener):
    """Writes no columnar form: a replay's blocks reach it through the protocol's default, as rows."""

    def __init__(self):
        self.starts, self.ema, self.load, self.events, self.ends, self.order = [], [], [], [], [], []
        self.closed = 0

    def on_start(self, start):
        self.starts.append(start)
        self.order.append(("start", None))

    def on_ema(self, s):
        self.ema.append(s)
        self.order.append(("ema", s.t_s))

    def on_load(self, s):
        self.load.append(s)
        self.order.append(("load_sim", s.t_s))

    def on_event(self, event):
        self.events.append(event)
        self.order.append(("event", event))

    def on_end(self, end):
        self.ends.append(end)
        self.order.append(("end", None))

    def close(self):
        self.closed += 1

    @property
    def identities(self):
        return [(d, i) for start in self.starts for d, i in start.identities.items()]
