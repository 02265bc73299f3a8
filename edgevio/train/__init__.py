"""Training of the zoo models: losses, previous-pose noise, the loop, checkpoints, evaluation.

    losses      seed 000 eqs. 1-5, seed 001 eqs. 3-5, a correct cosine quaternion loss, seed 003
    noise       perturbation of the previous-pose input channels (exposure bias)
    tasks       per-task data (synthetic or .npz directories), batch preparation and loss
    heldout     the held-out synthetic sequences
    loop        `train()`: seeded, resumable, atomic periodic checkpoints
    checkpoint  the .pt format `edgevio export` reads
    evaluate    auto-regressive rollout vs IMU dead reckoning (ATE / ARE RMSE)
"""
