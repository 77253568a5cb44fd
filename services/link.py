"""A service's link to its Zenoh router, as a transition table (`RouterWatch`), its timeouts `RouterLink`'s.

| state | event | next | why |
|---|---|---|---|
| connected, back | looked: not connected | gone since now | the router restarted, or the link was cut |
| gone since g | looked: connected | back at now | Zenoh reconnected the session; its declarations come back with it |
| gone since g | looked: not connected, now - g > wait_s | lost | the call that waits raises RouterLost |
| lost | looked: connected | back at now | |
| back at b | looked: connected, now - b >= peers_back_s | connected | the other services have had their time to return |

While `back`, a request that found no answer is asked again (`Service.retry_while_peers_return`): the other
services' sessions reconnect and declare their keys again after the router's return, each at its own pace.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from services.settings import RouterLink

RouterState = Literal["connected", "gone", "back", "lost"]


@dataclass
class RouterWatch:
    link: RouterLink
    state: RouterState = "connected"
    since: float = 0.0  # time.monotonic(): when the router went (gone, lost) or came back (back)
    last_outage_s: float = 0.0  # how long the last outage lasted

    def look(self, connected: bool, now: float) -> RouterState:
        """Whether this session has its router now; returns the new state."""
        if connected:
            if self.state in ("gone", "lost"):
                self.state, self.last_outage_s, self.since = "back", now - self.since, now
            elif self.state == "back" and now - self.since >= self.link.peers_back_s:
                self.state = "connected"
        elif self.state in ("connected", "back"):
            self.state, self.since = "gone", now
        elif self.state == "gone" and now - self.since > self.link.wait_s:
            self.state = "lost"
        return self.state
