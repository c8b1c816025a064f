"""Export directories (versioned, checksummed, written atomically) for the runtime. numpy only."""

from fabric_jax.artifacts.export import (  # noqa: F401
    SCHEMA_VERSION,
    ArtifactError,
    Artifacts,
    Coding,
    ModelTables,
    PolicyTables,
    atomic_write_bytes,
    coding_tables,
    export_artifacts,
    load_artifacts,
    pack_bits,
    sha256_file,
)

__all__ = [
    "SCHEMA_VERSION", "ArtifactError", "Artifacts", "Coding", "ModelTables", "PolicyTables",
    "atomic_write_bytes", "coding_tables", "export_artifacts", "load_artifacts", "pack_bits", "sha256_file",
]
