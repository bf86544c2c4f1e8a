"""Ed25519 identities: who signed an ownership key or a head of the audit log.

An identity is a private key in a file (PKCS#8 PEM, mode 0600): ``$GUARDVLA_SIGNING_KEY``, else
``~/.config/guardvla/signing-key.pem``, made on first use. Its public half, as 64 hex digits, names the signer
(``fingerprint``: the first 16). A signature is over bytes the caller fixes (a key's checksums.json, an audit
log head); ``verify`` answers True or False and never raises on a malformed signature or public key.

The private key must stay with its owner: whoever holds it can sign keys and log heads in the owner's name.
"""

from __future__ import annotations

import os
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from guardvla.config import GuardVLAError

SIGNING_KEY_ENV = "GUARDVLA_SIGNING_KEY"
ALGORITHM = "ed25519"


def default_identity_path() -> Path:
    return Path(os.environ.get(SIGNING_KEY_ENV) or Path.home() / ".config" / "guardvla" / "signing-key.pem")


class Identity:
    """A private signing key and its public half."""

    def __init__(self, private: Ed25519PrivateKey, path: Path | None = None):
        self._private = private
        self.path = path
        raw = private.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
        self.public_hex = raw.hex()

    @property
    def fingerprint(self) -> str:
        return self.public_hex[:16]

    def sign(self, data: bytes) -> str:
        return self._private.sign(data).hex()

    @classmethod
    def generate(cls) -> "Identity":
        return cls(Ed25519PrivateKey.generate())

    @classmethod
    def load(cls, path: str | Path | None = None, create: bool = True) -> "Identity":
        """The identity in ``path`` (default_identity_path()); a missing file is made (mode 0600) when ``create``."""
        path = Path(path) if path is not None else default_identity_path()
        if not path.is_file():
            if not create:
                raise GuardVLAError(f"no signing key at {path} (set ${SIGNING_KEY_ENV} or create one with "
                                    f"`guardvla key identity`)")
            return cls._create(path)
        try:
            private = serialization.load_pem_private_key(path.read_bytes(), password=None)
        except (ValueError, TypeError) as e:
            raise GuardVLAError(f"signing key {path} cannot be read: {str(e).splitlines()[0][:120]}") from None
        if not isinstance(private, Ed25519PrivateKey):
            raise GuardVLAError(f"signing key {path} is not an Ed25519 key")
        return cls(private, path)

    @classmethod
    def _create(cls, path: Path) -> "Identity":
        ident = cls.generate()
        pem = ident._private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption())
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(pem)
        try:
            os.link(tmp, path)  # never replaces a key another process made meanwhile
        except FileExistsError:
            os.unlink(tmp)
            return cls.load(path, create=False)
        os.unlink(tmp)
        ident.path = path
        return ident


def verify(public_hex: str, signature_hex: str, data: bytes) -> bool:
    """True when ``signature_hex`` is ``public_hex``'s Ed25519 signature of ``data``."""
    try:
        pub = Ed25519PublicKey.from_public_bytes(bytes.fromhex(public_hex))
        pub.verify(bytes.fromhex(signature_hex), data)
        return True
    except (InvalidSignature, ValueError, TypeError):
        return False
