"""Ed25519 signing of model releases: the trainer signs `manifest.json`, gantries verify it.

The site holds one key pair. The trainer keeps the private key (PKCS#8 PEM, mode 0600); each
gantry holds only the public key (SubjectPublicKeyInfo PEM). The signature covers the manifest
text byte for byte (UTF-8), and the manifest carries the ONNX file's sha256, so a valid signature
plus a matching hash authenticates the model file (DESIGN.md "Storage").

`key_id` names a public key (the first 16 hex digits of the sha256 of its raw 32 bytes), so a
gantry can tell "signed by another site's key" apart from "forged".
"""

from __future__ import annotations

import hashlib
import os
from datetime import datetime
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from shared.errors import BadInput, Conflict, ModelError
from shared.messages import ModelRelease
from shared.model_manifest import MANIFEST_FILENAME, MODEL_FILENAME, ModelManifest, sha256_bytes, utc_now

__all__ = [
    "PRIVATE_KEY_FILENAME",
    "PUBLIC_KEY_FILENAME",
    "SignatureInvalid",
    "build_release",
    "generate_keypair",
    "key_id",
    "load_private_key",
    "load_public_key",
    "sign_manifest",
    "verify_manifest",
]

PRIVATE_KEY_FILENAME = "release_signing_key.pem"
PUBLIC_KEY_FILENAME = "release_signing_key.pub.pem"
_SIGNATURE_BYTES = 64
_PUBLIC_KEY_BYTES = 32


class SignatureInvalid(ModelError):
    """The signature does not verify with the trusted public key (forged, altered or other key)."""

    code = "bad_signature"


def generate_keypair(directory: Path, *, overwrite: bool = False) -> tuple[Path, Path]:
    """Write a new Ed25519 key pair into `directory`; returns (private key path, public key path).

    Refuses (Conflict) to replace an existing private key unless `overwrite`: losing it means
    every gantry must be given a new public key.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    private_path = directory / PRIVATE_KEY_FILENAME
    public_path = directory / PUBLIC_KEY_FILENAME
    if private_path.exists() and not overwrite:
        raise Conflict(f"{private_path} already exists; refusing to replace the site's signing key")
    key = Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    public_pem = key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    # Created with 0600 from the start: never world-readable, not even for a moment.
    fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(private_pem)
    public_path.write_bytes(public_pem)
    return private_path, public_path


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """The Ed25519 private key in a PEM file; BadInput naming the file otherwise."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise BadInput(f"private key {path} cannot be read: {exc}", code="bad_key") from exc
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise BadInput(f"private key {path} is not an unencrypted PEM key: {exc}", code="bad_key") from exc
    if not isinstance(key, Ed25519PrivateKey):
        raise BadInput(f"private key {path} is a {type(key).__name__}, not Ed25519", code="bad_key")
    return key


def load_public_key(path: Path) -> Ed25519PublicKey:
    """The Ed25519 public key in a file: PEM (SubjectPublicKeyInfo), the raw 32 bytes, or their
    64 hex digits (the trainer writes PEM and raw); ModelError naming the file otherwise."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ModelError(f"public key {path} cannot be read: {exc}", code="bad_key") from exc
    if len(data) == _PUBLIC_KEY_BYTES and not data.startswith(b"-----"):
        return Ed25519PublicKey.from_public_bytes(data)
    text = data.strip()
    if len(text) == 2 * _PUBLIC_KEY_BYTES:
        try:
            return Ed25519PublicKey.from_public_bytes(bytes.fromhex(text.decode("ascii")))
        except (ValueError, UnicodeDecodeError):
            pass
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise ModelError(f"public key {path} is not a PEM public key: {exc}", code="bad_key") from exc
    if not isinstance(key, Ed25519PublicKey):
        raise ModelError(f"public key {path} is a {type(key).__name__}, not Ed25519", code="bad_key")
    return key


def key_id(public_key: Ed25519PublicKey | Ed25519PrivateKey | Path) -> str:
    """A short stable name of a public key (a private key or a PEM path names its public key)."""
    if isinstance(public_key, Path):
        public_key = load_public_key(public_key)
    if isinstance(public_key, Ed25519PrivateKey):
        public_key = public_key.public_key()
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def sign_manifest(private_key_path: Path, manifest_json: str) -> str:
    """The hex Ed25519 signature over `manifest_json` (its UTF-8 bytes, exactly as given)."""
    key = load_private_key(private_key_path)
    return key.sign(manifest_json.encode("utf-8")).hex()


def verify_manifest(
    public_key_path: Path | Ed25519PublicKey, manifest_json: str, signature_hex: str
) -> None:
    """Return if `signature_hex` is a valid signature of `manifest_json`; SignatureInvalid if not."""
    key = public_key_path if isinstance(public_key_path, Ed25519PublicKey) else load_public_key(public_key_path)
    try:
        signature = bytes.fromhex(signature_hex)
    except (ValueError, TypeError) as exc:
        raise SignatureInvalid("signature is not hex") from exc
    if len(signature) != _SIGNATURE_BYTES:
        raise SignatureInvalid(f"signature has {len(signature)} bytes, Ed25519 has {_SIGNATURE_BYTES}")
    try:
        key.verify(signature, manifest_json.encode("utf-8"))
    except InvalidSignature as exc:
        raise SignatureInvalid("signature does not verify with the trusted public key") from exc


def build_release(
    model_dir: Path, private_key_path: Path, *, released_at: datetime | None = None
) -> tuple[ModelRelease, bytes]:
    """A signed ModelRelease of an exported model folder, plus its ONNX bytes (wire array `model`).

    Checks that the folder's manifest is valid and names the file's sha256 before signing:
    signing a manifest that does not match its file would only make every gantry reject it.
    """
    model_dir = Path(model_dir)
    manifest_json = (model_dir / MANIFEST_FILENAME).read_text(encoding="utf-8")
    try:
        manifest = ModelManifest.model_validate_json(manifest_json)
    except ValueError as exc:
        raise BadInput(f"{model_dir / MANIFEST_FILENAME} is not a valid manifest: {exc}") from exc
    model_bytes = (model_dir / MODEL_FILENAME).read_bytes()
    if sha256_bytes(model_bytes) != manifest.sha256:
        raise BadInput(f"{model_dir / MODEL_FILENAME} does not match the sha256 in its manifest")
    private_key = load_private_key(private_key_path)
    release = ModelRelease(
        version=manifest.version,
        manifest_json=manifest_json,
        signature_hex=private_key.sign(manifest_json.encode("utf-8")).hex(),
        key_id=key_id(private_key),
        released_at=released_at or utc_now(),
    )
    return release, model_bytes
