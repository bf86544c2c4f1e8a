"""Remote auditing and the ownership-key registry.

- :mod:`guardvla.audit.suspect`: the four calls verification needs from a suspect (local or remote).
- :mod:`guardvla.audit.protocol`: the msgpack wire format and its strict decoder.
- :mod:`guardvla.audit.server`: ``guardvla serve``, run by the suspect's provider (auth, limits, logs).
- :mod:`guardvla.audit.client`: the verifier's connection and :class:`RemoteSuspect`.
- :mod:`guardvla.audit.registry`: the SQLite store of protected models, keys and the append-only audit log.
"""
