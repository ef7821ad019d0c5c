"""snn_mh_core: reward-driven Metropolis-Hastings training of spiking-network controllers.

The ROS-free core of the project (plain numpy; Gymnasium for the environments): everything
numerical that the ROS nodes wire to topics lives here and runs alone too.

    lif             one-layer LIF network, batched over parameter sets
    mh              the Metropolis-Hastings chain (paper, Algorithm 1, and options)
    config          TrainConfig: the training procedure's settings
    seeds           seed streams and episode roles
    trainer         Trainer: one chain's training, held-out checks and final evaluation
    chains          ChainSet: several chains at once, one numbering
    checkpoint      the resumable state as versioned JSON
    episode_runner  Gymnasium episodes, numpy CartPole/Acrobot batches
    evaluator       BatchEvaluator: many episodes at once
    run_folder      summary.json, episodes.csv, best_params.json, reward_curve.png
    inprocess       the whole training in one process (`train_inprocess`)
    params          self-describing config fields: the node parameter tables

Reference: A. Safa, F. Mohsen, A. Al-Zawqari, "Learning to Control Dynamical Agents via
Spiking Neural Networks and Metropolis-Hastings Sampling".
"""
