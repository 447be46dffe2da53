"""The trainer refuses a training state older than the model its log says was trained further (a kept model with a
stale state would otherwise be trained again from the old epoch)."""
from trajgraph_ref.train import completed_epochs


def test_completed_epochs_reads_the_highest_epoch_line(tmp_path):
    log = tmp_path / "train.log"
    log.write_text("options: --epochs 40\n"
                   "epoch   1/40: loss 3.5 ...\n"
                   "resumed from x.state.pt: epoch 2\n"
                   "epoch   2/40: loss 3.0 ...\n"
                   "epoch   3/40: loss 2.9 ...\n")
    assert completed_epochs(str(log)) == 3
    assert completed_epochs(str(tmp_path / "missing.log")) == 0
    assert completed_epochs(None) == 0

