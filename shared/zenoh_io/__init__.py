"""Zenoh (eclipse-zenoh 1.10) on LeafGrasp's terms, one module per concern.

- `shared.zenoh_io.session`: client/router configs, opening and closing sessions, waiting for a router;
- `shared.zenoh_io.keys`: the key space, every key built there;
- `shared.zenoh_io.pubsub`: subscribers feeding asyncio queues;
- `shared.zenoh_io.query`: get / queryables with typed error replies;
- `shared.zenoh_io.liveliness`: tokens and discovery.

Zenoh delivers samples and queries on its own threads; nothing here blocks those threads: they
hand over to the asyncio loop with ``loop.call_soon_threadsafe`` (subscribers) or
``asyncio.run_coroutine_threadsafe`` (queryables, whose async handler replies from the loop).
Blocking calls (``zenoh.open``, ``get``) run in worker threads.
"""
