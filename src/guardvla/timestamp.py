"""RFC 3161 trusted timestamps: a third party's signed statement that a digest existed at a time.

A commitment's own time is the owner's clock. A timestamp authority (TSA) dates it independently: ``stamp`` sends
the commitment's sha256 to the authority's URL (an HTTP POST of a ``TimeStampReq``, RFC 3161 section 3.4) and
returns the token it answers (a CMS ``SignedData`` over a ``TSTInfo``); ``check`` verifies a token against the
digest it should cover and returns when and by whom it was signed. ``check`` verifies:

- the token is a SignedData over a TSTInfo whose message imprint is SHA-256 of exactly this digest;
- the signed attributes' message digest is the TSTInfo's hash, and the signer's signature over them holds
  (RSA PKCS#1 v1.5, ECDSA or Ed25519) under the certificate the token carries;
- with ``trusted`` certificates (PEM), that this certificate is one of them or directly issued by one.

Without ``trusted`` the token proves only that whoever holds the embedded certificate's key signed that time, and
``Stamp.trusted`` is False; anyone can run an authority, so a verifier passes the authority's certificate it
trusts (``guardvla verify --tsa-cert``). Not checked: revocation, certificate validity periods, the ESSCertID
attribute, chains longer than one issuer.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import secrets
import urllib.error
import urllib.request
from dataclasses import dataclass

from asn1crypto import cms, core, tsp
from cryptography import x509
from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec, ed25519, padding, rsa

from guardvla.errors import GuardVLAError

CONTENT_TYPE = "application/timestamp-query"
REPLY_TYPE = "application/timestamp-reply"
HASHES = {"sha256": hashes.SHA256, "sha384": hashes.SHA384, "sha512": hashes.SHA512}


@dataclass(frozen=True)
class Stamp:
    time: dt.datetime
    """The authority's genTime (aware, UTC)."""
    authority: str
    """The signing certificate's subject, as its RFC 4514 string."""
    trusted: bool
    """Whether the signing certificate is (or was issued by) one the verifier trusts."""
    serial: int


def _brief(e: Exception, n: int) -> str:
    """An exception's text on one line, at most ``n`` characters (asn1crypto's span lines)."""
    return " ".join(str(e).split())[:n]


def request(digest: bytes, nonce: int | None = None) -> bytes:
    """The DER TimeStampReq for a SHA-256 ``digest`` (32 bytes), asking for the authority's certificate."""
    if len(digest) != 32:
        raise GuardVLAError(f"a timestamp request takes a 32-byte sha256 digest, got {len(digest)} bytes")
    return tsp.TimeStampReq({
        "version": "v1", "cert_req": True, "nonce": nonce if nonce is not None else secrets.randbits(63),
        "message_imprint": {"hash_algorithm": {"algorithm": "sha256"}, "hashed_message": digest}}).dump()


def stamp(digest: bytes, url: str, timeout: float = 30.0) -> bytes:
    """Ask the authority at ``url`` to timestamp ``digest``; returns the token (DER ContentInfo), checked to cover
    ``digest`` and to answer this request's nonce (one-line errors for network and protocol failures)."""
    nonce = secrets.randbits(63)
    req = urllib.request.Request(url, data=request(digest, nonce), method="POST",
                                 headers={"Content-Type": CONTENT_TYPE, "Accept": REPLY_TYPE})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            body = r.read(1 << 20)
    except (urllib.error.URLError, OSError, ValueError) as e:
        raise GuardVLAError(f"timestamp authority {url} did not answer: {_brief(e, 120)}") from None
    try:
        info = _status(body)
        status, text = info["status"].native, info["status_string"].native
    except (ValueError, TypeError, KeyError) as e:
        raise GuardVLAError(f"timestamp authority {url} answered something that is not a TimeStampResp "
                            f"({_brief(e, 80)})") from None
    if status not in ("granted", "granted_with_mods"):
        raise GuardVLAError(f"timestamp authority {url} refused the request ({status}{': ' if text else ''}"
                            f"{'; '.join(text or [])})")
    try:
        der = tsp.TimeStampResp.load(body)["time_stamp_token"].dump()
    except (ValueError, TypeError, KeyError) as e:
        raise GuardVLAError(f"timestamp authority {url} granted the request but sent no token ({_brief(e, 80)})") \
            from None
    tst = _tst_info(der)
    if tst["nonce"].native != nonce:
        raise GuardVLAError(f"timestamp authority {url} answered another request (nonce differs)")
    check(der, digest)
    return der


def _status(body: bytes) -> tsp.PKIStatusInfo:
    """The PKIStatusInfo of a TimeStampResp (read alone: a refusal carries no token, which asn1crypto requires)."""
    outer = core.Sequence.load(body)
    return tsp.PKIStatusInfo.load(outer[0].dump())


def _tst_info(token: bytes) -> tsp.TSTInfo:
    try:
        info = cms.ContentInfo.load(token)
        if info["content_type"].native != "signed_data":
            raise ValueError(f"content type {info['content_type'].native}")
        encap = info["content"]["encap_content_info"]
        if encap["content_type"].native != "tst_info":
            raise ValueError(f"encapsulated content type {encap['content_type'].native}")
        tst = encap["content"].parsed
        tst.native  # parse it all now: a malformed field fails here, not later
        return tst
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise GuardVLAError(f"timestamp token is not an RFC 3161 token ({_brief(e, 80)})") from None


def _verify(cert: x509.Certificate, signature: bytes, data: bytes, algo: str, digest: str) -> None:
    key = cert.public_key()
    h = HASHES.get(digest)
    if isinstance(key, ed25519.Ed25519PublicKey):
        key.verify(signature, data)
    elif h is None:
        raise GuardVLAError(f"timestamp token is signed with digest {digest}, which is not supported")
    elif isinstance(key, rsa.RSAPublicKey):
        if algo == "rsassa_pss":
            key.verify(signature, data, padding.PSS(padding.MGF1(h()), padding.PSS.AUTO), h())
        else:
            key.verify(signature, data, padding.PKCS1v15(), h())
    elif isinstance(key, ec.EllipticCurvePublicKey):
        key.verify(signature, data, ec.ECDSA(h()))
    else:
        raise GuardVLAError(f"timestamp token is signed with a {type(key).__name__}, which is not supported")


def check(token: bytes, digest: bytes, trusted: list[bytes] = ()) -> Stamp:
    """Verify ``token`` (DER) as a timestamp of the SHA-256 ``digest``; ``trusted``: PEM certificates of the
    authorities the verifier trusts. Returns its Stamp; raises a one-line GuardVLAError naming what fails."""
    try:
        return _check(token, digest, trusted)
    except (ValueError, TypeError, KeyError, AttributeError, IndexError, OverflowError, UnsupportedAlgorithm) as e:
        # asn1crypto parses lazily: a malformed part surfaces where it is first read
        raise GuardVLAError(f"timestamp token is malformed ({_brief(e, 80)})") from None


def _check(token: bytes, digest: bytes, trusted: list[bytes]) -> Stamp:
    tst = _tst_info(token)
    imprint = tst["message_imprint"]
    if imprint["hash_algorithm"]["algorithm"].native != "sha256" or imprint["hashed_message"].native != digest:
        raise GuardVLAError("timestamp token covers another hash (its message imprint is not this commitment's "
                            "sha256)")
    sd = cms.ContentInfo.load(token)["content"]
    infos, certs = sd["signer_infos"], [c.chosen for c in sd["certificates"] or []]
    if len(infos) != 1 or not certs:
        raise GuardVLAError(f"timestamp token has {len(infos)} signer(s) and {len(certs)} certificate(s); "
                            "expected one signer and its certificate")
    si = infos[0]
    attrs = si["signed_attrs"]
    if not attrs:
        raise GuardVLAError("timestamp token has no signed attributes")
    digest_algo = si["digest_algorithm"]["algorithm"].native
    if digest_algo not in HASHES:
        raise GuardVLAError(f"timestamp token uses digest {digest_algo}, which is not supported")
    md = [a["values"][0].native for a in attrs if a["type"].native == "message_digest"]
    content = sd["encap_content_info"]["content"].contents
    if md != [hashlib.new(digest_algo, content).digest()]:
        raise GuardVLAError("timestamp token's signed message digest is not its TSTInfo's hash (the token was "
                            "changed)")
    sid = si["sid"]
    signer = None
    for c in certs:
        if sid.name == "issuer_and_serial_number":
            if (c.issuer == sid.chosen["issuer"] and c.serial_number == sid.chosen["serial_number"].native):
                signer = c
        elif c.key_identifier == sid.chosen.native:
            signer = c
    if signer is None:
        raise GuardVLAError("timestamp token does not carry its signer's certificate")
    cert = x509.load_der_x509_certificate(signer.dump())
    signed = b"\x31" + attrs.dump()[1:]  # signed over as a SET OF (RFC 5652 section 5.4), stored [0] IMPLICIT
    try:
        _verify(cert, si["signature"].native, signed, si["signature_algorithm"].signature_algo, digest_algo)
    except InvalidSignature:
        raise GuardVLAError("timestamp token's signature does not hold under its certificate") from None
    except (ValueError, TypeError) as e:
        raise GuardVLAError(f"timestamp token's signature cannot be checked ({_brief(e, 80)})") from None
    return Stamp(time=tst["gen_time"].native.astimezone(dt.timezone.utc), authority=cert.subject.rfc4514_string(),
                 trusted=_trusted(cert, trusted), serial=int(tst["serial_number"].native))


def _trusted(cert: x509.Certificate, trusted: list[bytes]) -> bool:
    for pem in trusted:
        try:
            anchor = x509.load_pem_x509_certificate(pem)
        except ValueError:
            raise GuardVLAError("a trusted timestamp authority certificate is not a PEM certificate") from None
        if anchor == cert:
            return True
        try:
            cert.verify_directly_issued_by(anchor)
            return True
        except (ValueError, TypeError, InvalidSignature):
            continue
    return False


__all__ = ["CONTENT_TYPE", "REPLY_TYPE", "Stamp", "check", "request", "stamp"]
