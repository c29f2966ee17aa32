"""Ed25519 release signing: key files, sign/verify, key ids, signed releases of a model folder."""

from __future__ import annotations

import json
import shutil
import stat
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ec import SECP256R1, generate_private_key

from services.grasp.settings import DEFAULT_MODEL_DIR
from shared.errors import BadInput, Conflict, ModelError
from shared.model_manifest import MANIFEST_FILENAME, MODEL_FILENAME, sha256_bytes
from shared.signing import (
    SignatureInvalid,
    build_release,
    generate_keypair,
    key_id,
    load_private_key,
    load_public_key,
    sign_manifest,
    verify_manifest,
    verify_release,
)

MANIFEST = '{"version": "graspcnn-x", "sha256": "' + "0" * 64 + '"}\n'


@pytest.fixture
def keys(tmp_path: Path) -> tuple[Path, Path]:
    return generate_keypair(tmp_path / "keys")


def test_generate_keypair_writes_pem_files_private_one_unreadable_by_others(
    keys: tuple[Path, Path], tmp_path: Path
) -> None:
    private, public = keys
    assert private.read_bytes().startswith(b"-----BEGIN PRIVATE KEY-----")
    assert public.read_bytes().startswith(b"-----BEGIN PUBLIC KEY-----")
    assert stat.S_IMODE(private.stat().st_mode) == 0o600
    load_private_key(private)
    first_id = key_id(public)
    with pytest.raises(Conflict, match="refusing to replace"):
        generate_keypair(tmp_path / "keys")
    again = generate_keypair(tmp_path / "keys", overwrite=True)
    assert key_id(again[1]) != first_id


def test_sign_and_verify_round_trip(keys: tuple[Path, Path]) -> None:
    private, public = keys
    signature = sign_manifest(private, MANIFEST)
    assert len(bytes.fromhex(signature)) == 64
    verify_manifest(public, MANIFEST, signature)
    verify_manifest(load_public_key(public), MANIFEST, signature)


@pytest.mark.parametrize(
    "change",
    [
        lambda m, s: (m.replace("graspcnn-x", "graspcnn-y"), s),  # altered manifest
        lambda m, s: (m.rstrip("\n"), s),  # one byte less: whitespace counts too
        lambda m, s: (m, s[:-2] + ("00" if s[-2:] != "00" else "11")),  # altered signature
        lambda m, s: (m, s[:-2]),  # truncated
        lambda m, s: (m, "zz" * 64),  # not hex
        lambda m, s: (m, ""),
    ],
)
def test_verify_rejects_any_change(keys: tuple[Path, Path], change: object) -> None:
    private, public = keys
    manifest, signature = change(MANIFEST, sign_manifest(private, MANIFEST))  # type: ignore[operator]
    with pytest.raises(SignatureInvalid):
        verify_manifest(public, manifest, signature)


def test_signature_of_another_key_does_not_verify(keys: tuple[Path, Path], tmp_path: Path) -> None:
    other_private, other_public = generate_keypair(tmp_path / "other")
    signature = sign_manifest(other_private, MANIFEST)
    with pytest.raises(SignatureInvalid, match="does not verify"):
        verify_manifest(keys[1], MANIFEST, signature)
    assert key_id(other_public) != key_id(keys[1])


def test_key_id_is_stable_and_names_the_public_key(keys: tuple[Path, Path]) -> None:
    private, public = keys
    kid = key_id(public)
    assert len(kid) == 16 and int(kid, 16) >= 0
    assert key_id(load_public_key(public)) == kid
    assert key_id(load_private_key(private)) == kid


def test_wrong_key_files_are_refused_with_their_name(keys: tuple[Path, Path], tmp_path: Path) -> None:
    private, public = keys
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a key")
    with pytest.raises(ModelError, match="garbage.pem"):
        load_public_key(garbage)
    with pytest.raises(ModelError, match="missing.pem"):
        load_public_key(tmp_path / "missing.pem")
    with pytest.raises(ModelError, match="garbage.pem"):
        load_private_key(garbage)
    ec = generate_private_key(SECP256R1())
    ec_pub = tmp_path / "ec.pub.pem"
    ec_pub.write_bytes(
        ec.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    with pytest.raises(ModelError, match="not Ed25519"):
        load_public_key(ec_pub)
    with pytest.raises(ModelError):
        load_public_key(private)  # a private key is not a public key file


def test_build_release_signs_a_model_folder(keys: tuple[Path, Path], tmp_path: Path) -> None:
    private, public = keys
    release, model = build_release(DEFAULT_MODEL_DIR, private, sequence=7)
    assert model == (DEFAULT_MODEL_DIR / MODEL_FILENAME).read_bytes()
    assert release.manifest_json == (DEFAULT_MODEL_DIR / MANIFEST_FILENAME).read_text()
    assert release.version == release.manifest().version
    assert release.key_id == key_id(public)
    assert release.sequence == 7 and release.weights_sha256 == sha256_bytes(model)
    verify_release(public, release)
    # The signature covers the envelope, not the manifest alone: a replayed release cannot be
    # dressed up with a fresh sequence, nor pointed at other weights.
    with pytest.raises(SignatureInvalid):
        verify_manifest(public, release.manifest_json, release.signature_hex)
    for change in ({"sequence": 8}, {"weights_sha256": "0" * 64}, {"version": "graspcnn-other"},
                   {"manifest_json": release.manifest_json + " "}):
        with pytest.raises(SignatureInvalid):
            verify_release(public, release.model_copy(update=change))

    broken = tmp_path / "broken"
    shutil.copytree(DEFAULT_MODEL_DIR, broken)
    raw = json.loads((broken / MANIFEST_FILENAME).read_text())
    raw["sha256"] = "f" * 64
    (broken / MANIFEST_FILENAME).write_text(json.dumps(raw))
    with pytest.raises(BadInput, match="does not match the sha256"):
        build_release(broken, private, sequence=1)


def test_public_key_as_raw_bytes_or_hex(keys: tuple[Path, Path], tmp_path: Path) -> None:
    private, public = keys
    raw = load_public_key(public).public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    (tmp_path / "key.pub").write_bytes(raw)  # the trainer also writes this form
    (tmp_path / "key.hex").write_text(raw.hex() + "\n")
    signature = sign_manifest(private, MANIFEST)
    for path in (tmp_path / "key.pub", tmp_path / "key.hex"):
        assert key_id(path) == key_id(public)
        verify_manifest(path, MANIFEST, signature)
