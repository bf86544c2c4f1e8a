"""Remote auditing: the suspect's side and the verifier's side of one connection (the key registry and the audit
log are guardvla.ledger).

- :mod:`guardvla.audit.suspect`: the four calls verification needs from a suspect (local or remote).
- :mod:`guardvla.audit.protocol`: the msgpack wire format and its strict decoder.
- :mod:`guardvla.audit.server`: ``guardvla serve``, run by the suspect's provider (auth, limits, logs).
- :mod:`guardvla.audit.client`: the verifier's connection and :class:`RemoteSuspect`.
- :mod:`guardvla.audit.hostile`: a misbehaving server, to test verifiers against.
"""
