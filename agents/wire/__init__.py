"""The wire between the processes of a run, split by job: the messages and their named
limits (:mod:`~agents.wire.messages`), the msgpack codec (:mod:`~agents.wire.codec`), the
receiver's guards (:mod:`~agents.wire.guards`), the key space (:mod:`~agents.wire.keys`), asking a
publisher for what it kept (:mod:`~agents.wire.asks`) and what a refusal is
(:mod:`~agents.wire.errors`). ``from agents import wire`` gives all their
public names; each is listed once, in its module's ``__all__``.
"""

from agents.wire import asks, codec, errors, guards, keys, messages
from agents.wire.asks import *  # noqa: F403
from agents.wire.codec import *  # noqa: F403
from agents.wire.errors import *  # noqa: F403
from agents.wire.guards import *  # noqa: F403
from agents.wire.keys import *  # noqa: F403
from agents.wire.messages import *  # noqa: F403

__all__ = [*errors.__all__, *messages.__all__, *codec.__all__, *guards.__all__, *keys.__all__,
           *asks.__all__]
