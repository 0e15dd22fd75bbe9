"""A few real training steps lower the loss; the saved model reloads with no flags and gives identical outputs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from gsdt_core.config import light_config
from gsdt_core.pipeline import Engine, StreamOptions
from gsdt_core.training.augment import AugmentSettings
from gsdt_core.training.collate import collate_pairs
from gsdt_core.training.datasets import MOTDataset
from gsdt_core.training.trainer import Trainer, TrainSettings, build_dataset

SEQ = Path(__file__).resolve().parents[2] / "data" / "MOT17-05-FRCNN"


def test_training_steps_lower_the_loss_and_the_checkpoint_reloads_identically(tmp_path: Path) -> None:
    cfg = light_config().replace(input_width=160, input_height=128, head_conv=16, emb_dim=16, name="train-test")
    data = MOTDataset([SEQ], name="mot17-05")
    dataset = build_dataset([data], (160, 128), seed=0, augment=AugmentSettings(output_size=(160, 128), train=False))
    settings = TrainSettings(epochs=1, lr=2e-3, optimizer="adamw", batch_size=2, workers=0, seed=0,
                             precision="fp32", init="none", log_every=1)
    trainer = Trainer(cfg, dataset, settings, tmp_path)
    batch = collate_pairs([dataset[0], dataset[3]])  # real frames with people
    assert int(batch["mask"].sum()) > 0
    losses = [trainer.train_step(batch)["total"] for _ in range(8)]
    assert losses[-1] < 0.8 * losses[0], losses
    trainer.epoch = 1
    trainer.save()

    # model.pt carries its configuration: it loads with no flags and tracks exactly like the trained network.
    loaded = Engine.load(tmp_path / "model.pt", optimize=False)
    assert loaded.config == trainer.model.config
    assert loaded.config.extras["backbone_init"] == {"init": "none"}
    trained = Engine(trainer.model, optimize=False)
    image = cv2.imread(str(SEQ / "img1" / "000001.jpg"))
    assert image is not None
    x = torch.from_numpy(np.stack([cv2.resize(image, (160, 128))[:, :, ::-1].transpose(2, 0, 1) / 255.0])).float()
    with torch.no_grad():
        a = trained.model(x).layers
        b = loaded.model(x).layers
    for layer in a:
        for name in a[layer]:
            assert torch.equal(a[layer][name], b[layer][name])
    ra = trained.step(trained.new_stream(StreamOptions(det_thresh=0.05)), image)
    rb = loaded.step(loaded.new_stream(StreamOptions(det_thresh=0.05)), image)
    assert [(t.track_id, t.box) for t in ra.tracks] == [(t.track_id, t.box) for t in rb.tracks]
