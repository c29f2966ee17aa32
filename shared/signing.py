"""Ed25519 signing of model releases: the trainer holds the site's private key, gantries the public one.

A release's signature is Ed25519 over its envelope (`release_envelope`): canonical JSON of the
model version, the release sequence, the sha256 of `manifest_json` exactly as sent and the
weights' sha256, carried as lowercase hex (`signature_hex`). A valid signature plus matching
hashes authenticates manifest and file, and the signed sequence lets a gantry refuse an old
release offered again (DESIGN.md "Storage"). Both sides use this one module: the trainer signs
(`ReleaseSigner`, `build_release`, `sign_release`), grasp verifies (`verify_release`).

Key files (`generate_keypair`):
- private key: PKCS#8 PEM, unencrypted, mode 0600 (``release_signing_key.pem``);
- public key: SubjectPublicKeyInfo PEM (``release_signing_key.pub.pem``) and the raw 32 bytes
  (``release_signing_key.pub``). `load_public_key` accepts either file, the raw 32 bytes, their 64
  hex digits, or PEM text.

`key_id` is the first 16 hex digits of sha256(raw 32-byte public key): it names the key in a
release so that a gantry holding several public keys (key rotation) can pick the right one.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from datetime import datetime
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from shared.errors import BadInput, Conflict, ModelError
from shared.messages import ModelRelease
from shared.model_manifest import MANIFEST_FILENAME, MODEL_FILENAME, ModelManifest, sha256_bytes, utc_now

__all__ = [
    "SignatureInvalid",
    "build_release",
    "PRIVATE_KEY_FILENAME",
    "PUBLIC_KEY_FILENAME",
    "PUBLIC_KEY_PEM_FILENAME",
    "ReleaseSigner",
    "generate_keypair",
    "key_id",
    "load_private_key",
    "load_public_key",
    "public_key_bytes",
    "release_envelope",
    "sign_manifest",
    "sign_release",
    "verify_manifest",
    "verify_release",
]

log = logging.getLogger(__name__)

PRIVATE_KEY_FILENAME = "release_signing_key.pem"
PUBLIC_KEY_FILENAME = "release_signing_key.pub"  # raw 32 bytes
PUBLIC_KEY_PEM_FILENAME = "release_signing_key.pub.pem"
_SIGNATURE_BYTES = 64
_RAW = serialization.Encoding.Raw
_RAW_FORMAT = serialization.PublicFormat.Raw


class SignatureInvalid(ModelError):
    """The signature does not verify with the trusted public key (forged, altered or other key)."""

    code = "bad_signature"


def _write_private(path: Path, data: bytes, mode: int) -> None:
    """Write a new file atomically with `mode` from the start (never readable by others)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # link + unlink instead of replace: an existing key must never be overwritten.
        os.link(tmp, path)
    except FileExistsError:
        raise Conflict(f"{path} already exists; refusing to replace the site's signing key") from None
    finally:
        Path(tmp).unlink(missing_ok=True)


def generate_keypair(directory: Path, *, overwrite: bool = False) -> tuple[Path, Path]:
    """Create a new site key pair in `directory`; returns (private PEM path, public PEM path).

    Also writes the raw 32-byte public key (``release_signing_key.pub``). Refuses (Conflict) when a
    private key already exists there, unless `overwrite`: losing it means every gantry must be
    given a new public key.
    """
    directory = Path(directory)
    private = Ed25519PrivateKey.generate()
    pem = private.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    public = private.public_key()
    private_path = directory / PRIVATE_KEY_FILENAME
    if overwrite:
        private_path.unlink(missing_ok=True)
    _write_private(private_path, pem, 0o600)
    pub_pem = public.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    pub_pem_path = directory / PUBLIC_KEY_PEM_FILENAME
    for path, data in ((pub_pem_path, pub_pem), (directory / PUBLIC_KEY_FILENAME, public_key_bytes(public))):
        path.unlink(missing_ok=True)  # a stale public key beside a new private key would mislead
        _write_private(path, data, 0o644)
    log.warning("generated a new release signing key %s in %s", key_id(public), directory)
    return private_path, pub_pem_path


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """The Ed25519 private key in a PEM (PKCS#8) file; ModelError naming the file otherwise."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise ModelError(f"{path}: release signing key is missing") from None
    except OSError as exc:
        raise ModelError(f"{path}: cannot read the release signing key: {exc}") from exc
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise ModelError(f"{path}: not an unencrypted PEM private key: {exc}") from exc
    if not isinstance(key, Ed25519PrivateKey):
        raise ModelError(f"{path}: the release signing key is a {type(key).__name__}, not Ed25519")
    return key


def load_public_key(source: Ed25519PublicKey | bytes | str | Path) -> Ed25519PublicKey:
    """An Ed25519 public key from a key object, raw 32 bytes, 64 hex digits, PEM text/bytes or a
    file holding any of those. BadInput when it is none of them."""
    if isinstance(source, Ed25519PublicKey):
        return source
    data: bytes
    if isinstance(source, Path):
        # A configured key file that is wrong is the service's set-up fault: ModelError naming it.
        try:
            data = source.read_bytes()
        except OSError as exc:
            raise ModelError(f"public key {source} cannot be read: {exc}", code="bad_key") from exc
        try:
            return load_public_key(data)
        except BadInput as exc:
            raise ModelError(f"public key {source}: {exc.message}", code="bad_key") from exc
    elif isinstance(source, str):
        data = source.encode()
    else:
        data = bytes(source)
    if len(data) == 32:
        return Ed25519PublicKey.from_public_bytes(data)
    text = data.strip()
    if len(text) == 64:
        try:
            return Ed25519PublicKey.from_public_bytes(bytes.fromhex(text.decode("ascii")))
        except (ValueError, UnicodeDecodeError):
            pass
    if text.startswith(b"-----BEGIN"):
        try:
            key = serialization.load_pem_public_key(text)
        except (ValueError, TypeError) as exc:
            raise BadInput(f"not a PEM public key: {exc}") from exc
        if isinstance(key, Ed25519PublicKey):
            return key
        raise BadInput(f"public key is a {type(key).__name__}, not Ed25519")
    raise BadInput("a public key must be raw 32 bytes, 64 hex digits or PEM")


def public_key_bytes(key: Ed25519PublicKey | Ed25519PrivateKey) -> bytes:
    """The raw 32-byte public key (of a private key: its public half)."""
    public = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    return public.public_bytes(_RAW, _RAW_FORMAT)


def key_id(public_key: Ed25519PublicKey | Ed25519PrivateKey | bytes | str | Path) -> str:
    """First 16 hex digits of sha256 over the raw 32-byte public key."""
    if isinstance(public_key, Ed25519PrivateKey):
        raw = public_key_bytes(public_key)
    else:
        raw = public_key_bytes(load_public_key(public_key))
    return hashlib.sha256(raw).hexdigest()[:16]


def sign_manifest(private_key: Path | Ed25519PrivateKey, manifest_json: str) -> str:
    """Hex Ed25519 signature over the UTF-8 bytes of `manifest_json` (128 hex digits)."""
    key = private_key if isinstance(private_key, Ed25519PrivateKey) else load_private_key(private_key)
    return key.sign(manifest_json.encode("utf-8")).hex()


def verify_manifest(
    public_key: Ed25519PublicKey | bytes | str | Path, manifest_json: str, signature_hex: str
) -> None:
    """Return if `signature_hex` is a valid signature of `manifest_json`; SignatureInvalid if not."""
    key = load_public_key(public_key)
    try:
        signature = bytes.fromhex(signature_hex)
    except (ValueError, TypeError):
        raise SignatureInvalid("release signature is not hex") from None
    if len(signature) != _SIGNATURE_BYTES:
        raise SignatureInvalid(f"signature has {len(signature)} bytes, Ed25519 has {_SIGNATURE_BYTES}")
    try:
        key.verify(signature, manifest_json.encode("utf-8"))
    except InvalidSignature:
        raise SignatureInvalid(f"release signature does not verify with key {key_id(key)}") from None


ENVELOPE_SCHEMA = "leafgrasp.release_envelope/1"


def release_envelope(*, version: str, sequence: int, manifest_json: str, weights_sha256: str, key_id: str) -> bytes:
    """The bytes a release signature covers: canonical JSON (sorted keys, no spaces)."""
    return json.dumps(
        {
            "schema": ENVELOPE_SCHEMA,
            "version": version,
            "sequence": int(sequence),
            "manifest_sha256": hashlib.sha256(manifest_json.encode("utf-8")).hexdigest(),
            "weights_sha256": weights_sha256,
            "key_id": key_id,
        },
        sort_keys=True,
        separators=(",", ":"),
    ).encode("utf-8")


def sign_release(
    private_key: Path | Ed25519PrivateKey,
    manifest_json: str,
    model_bytes: bytes,
    *,
    sequence: int,
    released_at: datetime | None = None,
) -> ModelRelease:
    """A signed ModelRelease of `manifest_json` + `model_bytes` at `sequence` (≥ 1).

    Checks that the manifest is valid and names the bytes' sha256 before signing: signing a
    manifest that does not match its file would only make every gantry reject it.
    """
    try:
        manifest = ModelManifest.model_validate_json(manifest_json)
    except ValueError as exc:
        raise BadInput(f"not a valid manifest: {exc}") from exc
    weights = sha256_bytes(model_bytes)
    if weights != manifest.sha256:
        raise BadInput(f"{manifest.version}: the model file does not match the sha256 in its manifest")
    key = private_key if isinstance(private_key, Ed25519PrivateKey) else load_private_key(private_key)
    kid = key_id(key)
    envelope = release_envelope(version=manifest.version, sequence=sequence, manifest_json=manifest_json,
                                weights_sha256=weights, key_id=kid)
    return ModelRelease(
        version=manifest.version,
        sequence=sequence,
        manifest_json=manifest_json,
        weights_sha256=weights,
        signature_hex=key.sign(envelope).hex(),
        key_id=kid,
        released_at=released_at or utc_now(),
    )


def verify_release(public_key: Ed25519PublicKey | bytes | str | Path, release: ModelRelease) -> None:
    """Return if `release`'s signature covers its envelope (version, sequence, manifest, weights
    hash, key id) under `public_key`; SignatureInvalid otherwise. The caller still checks the
    bytes against `weights_sha256` and the manifest."""
    key = load_public_key(public_key)
    try:
        signature = bytes.fromhex(release.signature_hex)
    except (ValueError, TypeError):
        raise SignatureInvalid("release signature is not hex") from None
    if len(signature) != _SIGNATURE_BYTES:
        raise SignatureInvalid(f"signature has {len(signature)} bytes, Ed25519 has {_SIGNATURE_BYTES}")
    envelope = release_envelope(version=release.version, sequence=release.sequence,
                                manifest_json=release.manifest_json, weights_sha256=release.weights_sha256,
                                key_id=release.key_id)
    try:
        key.verify(signature, envelope)
    except InvalidSignature:
        raise SignatureInvalid(f"release signature does not verify with key {key_id(key)}") from None


def build_release(
    model_dir: Path,
    private_key_path: Path | Ed25519PrivateKey,
    *,
    sequence: int,
    released_at: datetime | None = None,
) -> tuple[ModelRelease, bytes]:
    """A signed ModelRelease of an exported model folder at `sequence`, plus its ONNX bytes
    (wire array `model`)."""
    model_dir = Path(model_dir)
    manifest_json = (model_dir / MANIFEST_FILENAME).read_text(encoding="utf-8")
    model_bytes = (model_dir / MODEL_FILENAME).read_bytes()
    try:
        release = sign_release(private_key_path, manifest_json, model_bytes, sequence=sequence,
                               released_at=released_at)
    except BadInput as exc:
        raise BadInput(f"{model_dir}: {exc.message}") from exc
    return release, model_bytes


class ReleaseSigner:
    """The site's private key, loaded once; signs manifests."""

    def __init__(self, private_key: Ed25519PrivateKey, path: Path | None = None) -> None:
        self._key = private_key
        self.path = path
        self.key_id = key_id(private_key)
        self.public_key_raw = public_key_bytes(private_key)

    @classmethod
    def from_file(cls, path: Path, *, create: bool = False) -> ReleaseSigner:
        """Load `path`; with ``create`` a missing key is generated there first (development only:
        outside it the key must be provisioned, since gantries must already trust it)."""
        path = Path(path)
        if not path.exists():
            if not create:
                raise ModelError(
                    f"{path}: release signing key is missing; provision one (see "
                    "shared.signing.generate_keypair) or run in development"
                )
            if path.name != PRIVATE_KEY_FILENAME:
                raise BadInput(f"a generated key is named {PRIVATE_KEY_FILENAME}; got {path}")
            generate_keypair(path.parent)
        return cls(load_private_key(path), path)

    def public_key(self) -> Ed25519PublicKey:
        return self._key.public_key()

    def sign(self, manifest_json: str) -> str:
        return sign_manifest(self._key, manifest_json)

    def sign_release(
        self, manifest_json: str, model_bytes: bytes, *, sequence: int, released_at: datetime | None = None
    ) -> ModelRelease:
        return sign_release(self._key, manifest_json, model_bytes, sequence=sequence, released_at=released_at)
