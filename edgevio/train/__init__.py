"""Training of the zoo models: losses, previous-pose noise, the loop, checkpoints, evaluation.

    losses      seed 000 eqs. 1-5, seed 001 eqs. 3-5, a correct cosine quaternion loss, seed 003
    noise       perturbation of the previous-pose input channels (exposure bias)
    pose7       seed-000 training data: synthetic sequences or train.npz/val.npz
    loop        `train()`: seeded, resumable, atomic periodic checkpoints
    checkpoint  the .pt format `edgevio export` reads
    evaluate    auto-regressive rollout vs IMU dead reckoning (ATE / ARE RMSE)
"""
