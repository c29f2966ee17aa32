"""Release signing: Ed25519 over the manifest JSON, verifiable with cryptography's own public key API."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from shared.errors import BadInput, Conflict, ModelError
from shared.signing import (
    PRIVATE_KEY_FILENAME,
    PUBLIC_KEY_FILENAME,
    ReleaseSigner,
    generate_keypair,
    key_id,
    load_private_key,
    load_public_key,
    public_key_bytes,
    sign_manifest,
    verify_manifest,
)

MANIFEST = (Path(__file__).resolve().parents[2] / "services/grasp/default_model/manifest.json").read_text()


def test_signature_verifies_with_cryptography_public_key_api(tmp_path: Path) -> None:
    private_path, public_pem_path = generate_keypair(tmp_path)
    signature_hex = sign_manifest(private_path, MANIFEST)
    assert len(signature_hex) == 128 and int(signature_hex, 16) >= 0

    # What a gantry does with nothing but cryptography and the public key file.
    public = serialization.load_pem_public_key(public_pem_path.read_bytes())
    assert isinstance(public, Ed25519PublicKey)
    public.verify(bytes.fromhex(signature_hex), MANIFEST.encode("utf-8"))  # raises if invalid
    raw = Ed25519PublicKey.from_public_bytes((tmp_path / PUBLIC_KEY_FILENAME).read_bytes())
    raw.verify(bytes.fromhex(signature_hex), MANIFEST.encode("utf-8"))
    with pytest.raises(InvalidSignature):
        public.verify(bytes.fromhex(signature_hex), (MANIFEST + " ").encode("utf-8"))

    verify_manifest(public_pem_path, MANIFEST, signature_hex)
    with pytest.raises(ModelError, match="does not verify"):
        verify_manifest(public_pem_path, MANIFEST.replace("graspcnn", "graspCNN", 1), signature_hex)
    with pytest.raises(ModelError, match="not hex"):
        verify_manifest(public_pem_path, MANIFEST, "zz")


def test_key_files_and_formats(tmp_path: Path) -> None:
    private_path, public_pem_path = generate_keypair(tmp_path)
    assert private_path.name == PRIVATE_KEY_FILENAME
    assert stat.S_IMODE(private_path.stat().st_mode) == 0o600
    assert private_path.read_bytes().startswith(b"-----BEGIN PRIVATE KEY-----")
    private = load_private_key(private_path)
    raw = public_key_bytes(private)
    assert len(raw) == 32
    # Every accepted public-key form names the same key.
    ids = {
        key_id(private),
        key_id(public_pem_path),
        key_id(tmp_path / PUBLIC_KEY_FILENAME),
        key_id(raw),
        key_id(raw.hex()),
        key_id(public_pem_path.read_text()),
    }
    assert len(ids) == 1 and len(ids.pop()) == 16
    with pytest.raises(Conflict):
        generate_keypair(tmp_path)  # never overwrites a key
    with pytest.raises(BadInput):
        load_public_key(b"not a key")


def test_signer_loads_or_refuses(tmp_path: Path) -> None:
    path = tmp_path / "keys" / PRIVATE_KEY_FILENAME
    with pytest.raises(ModelError, match="missing"):
        ReleaseSigner.from_file(path)
    signer = ReleaseSigner.from_file(path, create=True)
    again = ReleaseSigner.from_file(path)
    assert again.key_id == signer.key_id
    sig = signer.sign(MANIFEST)
    signer.public_key().verify(bytes.fromhex(sig), MANIFEST.encode())
    # Ed25519 is deterministic: the same manifest always gets the same signature.
    assert again.sign(MANIFEST) == sig
    (tmp_path / "bad.pem").write_text("garbage")
    with pytest.raises(ModelError, match="PEM"):
        load_private_key(tmp_path / "bad.pem")
