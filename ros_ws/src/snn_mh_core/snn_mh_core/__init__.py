"""snn_mh_core: reward-driven Metropolis-Hastings training of spiking-network controllers.

The ROS-free core of the project (plain numpy; Gymnasium for the environments): everything
numerical that the ROS nodes wire to topics lives here and runs alone too.

    lif             one-layer LIF network, batched over parameter sets
    mh              the Metropolis-Hastings chain (paper, Algorithm 1, and options)
    config          TrainConfig: the training procedure's settings
    params          self-describing config fields: the node parameter tables
    seeds           seed streams and episode roles
    validation      the sequential check of a candidate on the validation seeds
    confidence      the test mean's confidence interval from the return bounds
    trainer         Trainer: one chain's training, validation checks and final test
    chains          ChainSet: several chains at once, one numbering
    checkpoint      the resumable state as versioned JSON
    warm_start      a run whose chains start at another run's best theta
    episode_runner  Gymnasium episodes, numpy CartPole/Acrobot batches
    randomization   CartPole-v1 on a randomised rig (domain randomisation)
    batches         the batch factory: which batch of episode slots runs an env id
    task_defaults   per-task settings (input_scale) when none is given
    evaluator       BatchEvaluator: many episodes at once
    best_params     best_params.json: reading, checking, constrained values (its one owner)
    evaluation      evaluation.json and its histogram (`make evaluate`)
    hold            falls, times to fall and MTBF of long episodes (`HOLD_S=`, rig-study)
    run_folder      summary.json, episodes.csv, validation.csv, reward_curve.png
    inprocess       the whole training in one process (`train_inprocess`)
    nir_export      best_params.json -> policy.nir (`export_nir`)
    nir_sim         the project's own NIR interpreter

Reference: A. Safa, F. Mohsen, A. Al-Zawqari, "Learning to Control Dynamical Agents via
Spiking Neural Networks and Metropolis-Hastings Sampling".
"""
