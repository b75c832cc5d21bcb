"""What a VLA process needs to talk to vigil: a `Publisher` for its signals and `Subscriber`s
for vigil's monitor results and commands. The contract itself is `vigil_ipc`."""

from .ipc import config, create_node, open_event, open_pubsub, service_for
from .publisher import Publisher, as_array
from .subscriber import Frame, Subscriber

__all__ = ["Publisher", "Subscriber", "Frame", "as_array", "config", "create_node",
           "open_event", "open_pubsub", "service_for"]
