# Parameters of mh_sampler_node (defaults shown).  Use with:
#   ros2 run mh_sampler mh_sampler_node --ros-args --params-file <this file>
/**/mh_sampler:  # any namespace: worker pairs run in /<ns>
  ros__parameters:
    seed: 0                      # chain seed; training episode seeds are seed * 10^6 + k
    episodes: 400                # training budget in environment episodes (both roles counted)
    output_dir: runs/latest      # run folder
    proposal_std: 0.6            # Gaussian random-walk proposal std in theta space (docs/results.md)
    independence_prob: 0.2       # share of proposals drawn fresh from the prior (escapes plateaus)
    adaptation: none             # none | scale | ram: adapt the random-walk step to target_acceptance
    target_acceptance: 0.234     # acceptance rate the adaptation aims at
    adaptation_exponent: 0.6666666666666666   # g of the adaptation step size min(1, d n^-g)
    prior_std: 1.0               # zero-mean Gaussian prior std on theta
    acceptance: tempered         # tempered: exp((R'-R)/T); shifted: (R'+c)/(R+c) (paper ratio, c = shift)
    temperature: 10.0            # T of the tempered rule (return units)
    reward_shift: .nan           # c of the shifted rule; .nan = max_episode_steps + 1
    best: sample_mean            # sample_mean (project default) or proposal_return (Algorithm 1)
    best_min_episodes: 1         # episodes a sample needs before it can be best (sample_mean)
    evals_per_iteration: 1       # episodes per role per iteration (1 = paper)
    common_random_numbers: true  # proposal and current sample scored on the same seeds
    heldout_episodes: 100        # held-out evaluation episodes (seeds 10^12 + i)
    heldout_checks: true         # check a new best on the held-out seeds once it reaches the threshold
    stop_when_solved: true       # end training once a held-out check passes
    chains: 1                    # independent chains at once (chain c: seed * chains + c, episodes // chains)
    episode_timeout_s: 60.0      # re-request an episode whose result has not come after this long
    max_attempts: 5              # aborted runs of one episode before training fails
    max_in_flight: 0             # episode requests outstanding at once; 0 = plant batch_size + 1
    conflict_timeout_s: 120.0    # give up if two plants or policies publish this long
    resume: true                 # continue from output_dir/checkpoint.pkl if it exists (removed when a run finishes)
    min_request_subscribers: 2   # plant + policy (+1 for a recorder)
    min_workers: 1               # workers:=auto or a list: start once this many pairs are ready
    startup_timeout_s: 60.0      # wait this long for plant/info and policy/layout
