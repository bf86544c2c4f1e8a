"""A small RFC 3161 timestamp authority the tests start themselves (no network): an HTTP server on 127.0.0.1
that answers a TimeStampReq with a token signed by a fresh key and its self-signed certificate.

``Authority(clock=...)`` runs one; ``.url``, ``.cert_pem``; ``.refuse = True`` makes it answer "rejection".
"""

from __future__ import annotations

import datetime as dt
import hashlib
import http.server
import itertools
import threading

from asn1crypto import algos, cms, core, tsp
from asn1crypto import x509 as ax509
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


def certificate(name: str = "GuardVLA test TSA", issuer_key=None, issuer_name=None):
    """A fresh ECDSA P-256 key and a certificate for it with the timeStamping usage (self-signed unless an
    issuer's key and name are given)."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer_name or subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(days=1)).not_valid_after(now + dt.timedelta(days=30))
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.TIME_STAMPING]), critical=True)
            .sign(issuer_key or key, hashes.SHA256()))
    return key, cert


def token(imprint: tsp.MessageImprint, nonce, key, cert, at: dt.datetime, serial: int) -> cms.ContentInfo:
    """A timestamp token over ``imprint`` signed by ``key`` (whose certificate is ``cert``)."""
    tst = tsp.TSTInfo({"version": "v1", "policy": "1.3.6.1.4.1.99999.1", "message_imprint": imprint,
                       "serial_number": serial, "gen_time": core.GeneralizedTime(at), "nonce": nonce})
    attrs = cms.CMSAttributes([
        cms.CMSAttribute({"type": "content_type", "values": ["tst_info"]}),
        cms.CMSAttribute({"type": "message_digest", "values": [hashlib.sha256(tst.dump()).digest()]})])
    acert = ax509.Certificate.load(cert.public_bytes(serialization.Encoding.DER))
    signer = cms.SignerInfo({
        "version": "v1",
        "sid": cms.SignerIdentifier({"issuer_and_serial_number": cms.IssuerAndSerialNumber(
            {"issuer": acert.issuer, "serial_number": acert.serial_number})}),
        "digest_algorithm": algos.DigestAlgorithm({"algorithm": "sha256"}), "signed_attrs": attrs,
        "signature_algorithm": algos.SignedDigestAlgorithm({"algorithm": "sha256_ecdsa"}),
        "signature": key.sign(attrs.dump(), ec.ECDSA(hashes.SHA256()))})
    sd = cms.SignedData({
        "version": "v3", "digest_algorithms": [algos.DigestAlgorithm({"algorithm": "sha256"})],
        "encap_content_info": {"content_type": "tst_info", "content": cms.ParsableOctetString(tst.dump())},
        "certificates": [acert], "signer_infos": [signer]})
    return cms.ContentInfo({"content_type": "signed_data", "content": sd})


class Authority:
    """A running test authority (a context manager)."""

    def __init__(self, clock=None, key_cert=None):
        self.key, self.cert = key_cert or certificate()
        self.cert_pem = self.cert.public_bytes(serialization.Encoding.PEM)
        self.clock = clock or (lambda: dt.datetime.now(dt.timezone.utc).replace(microsecond=0))
        self.refuse = False
        self.serials = itertools.count(1)
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 (http.server's name)
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                req = tsp.TimeStampReq.load(body)
                if outer.refuse:
                    status = tsp.PKIStatusInfo({"status": "rejection", "status_string": ["refused"]}).dump()
                    out = b"\x30" + bytes([len(status)]) + status  # a TimeStampResp without a token
                else:
                    out = tsp.TimeStampResp({"status": {"status": "granted"}, "time_stamp_token": token(
                        req["message_imprint"], req["nonce"].native, outer.key, outer.cert, outer.clock(),
                        next(outer.serials))}).dump()
                self.send_response(200)
                self.send_header("Content-Type", "application/timestamp-reply")
                self.send_header("Content-Length", str(len(out)))
                self.end_headers()
                self.wfile.write(out)

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/tsr"

    def __enter__(self) -> "Authority":
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()
