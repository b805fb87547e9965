"""`prepare_config`: every config field a TFD policy fills in itself, derived in one place before it is built.

    encoder = prepare_config(config, dataset_meta)   # first thing in the policy's __init__

From the training data (LeRobot's factory passes its metadata as `dataset_meta`; none when a saved policy is
loaded):
    input_features, embedding_keys      a `lerobot-tfd-embed` dataset: the policy trains from its embeddings
                                        (`policies.embeddings.adopt_embeddings`), checked to be its encoder's
    train_suite, train_views, train_task    the recorder's `meta/tfd_record.json` (`envs.views`): what the
                                        view check compares an env's view with
From the encoder (`policies.policy_encoder.build_encoder`):
    resolved_encoder, encoder_image_size    what `encoder` resolved to: a saved policy is rebuilt from it
    tags                                the Hub tags naming the encoder (`policies.card.encoder_tags`)
"""

from __future__ import annotations

from typing import Any

from lerobot_tfd.encoders import TFDEncoder
from lerobot_tfd.envs import views
from lerobot_tfd.policies.card import encoder_tags
from lerobot_tfd.policies.embeddings import (
    EmbeddingsMismatchError,
    adopt_embeddings,
    check_embedding_identity,
    read_embeddings_record,
)
from lerobot_tfd.policies.policy_encoder import build_encoder


def prepare_config(config: Any, dataset_meta: Any = None, embeddings_ok: bool = True) -> TFDEncoder:
    """Fill in `config`'s derived fields (see the module docstring), validating its features once the
    embeddings are adopted, and return the encoder that had to be built to know what it resolved to. A policy
    that needs the images themselves (`embeddings_ok=False`: its backbone's map, not one embedding) refuses a
    `lerobot-tfd-embed` dataset."""
    root = dataset_meta.root if dataset_meta is not None else None
    embeddings = read_embeddings_record(root) if root is not None else None
    if embeddings is not None and not embeddings_ok:
        raise EmbeddingsMismatchError(
            f"{root} is a lerobot-tfd-embed dataset (one embedding per frame): {config.type} needs its "
            "encoder's dense map, so it trains on the images -- pass the source dataset"
        )
    if embeddings is not None:
        adopt_embeddings(config, embeddings, root)
    config.validate_features()
    if root is not None:
        suite, cameras = views.dataset_views(root)
        config.train_suite, config.train_views = suite, (cameras or None)
        config.train_task = views.dataset_task(root)
    encoder, config.resolved_encoder = build_encoder(config)
    config.encoder_image_size = encoder.image_size
    if embeddings is not None:
        check_embedding_identity(embeddings, encoder.identity(), root)
    config.tags = sorted(set(config.tags or []) | set(encoder_tags(config)))
    return encoder
