"""Run by the DDP test under torchrun: train a few steps, then save this rank's weights."""
import sys

import torch

from t2s.config import load_config
from t2s.engine.train import train

if __name__ == "__main__":
    out, overrides = sys.argv[1], sys.argv[2:]
    cfg = load_config("tiny", overrides)
    summary = train(cfg, out, progress=False, keep_model=True,
                    evaluate_fn=lambda model, cfg, n: {})
    torch.save({k: v.detach().clone() for k, v in summary["model"].state_dict().items()},
               f"{out}/weights_rank{summary['rank']}.pt")
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
