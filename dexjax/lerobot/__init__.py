"""LeRobotDataset v3.0 out and in (the room above analysis: it replays episodes through
dexjax.analysis and validates through dexjax.sim): dexjax demos or evaluation episodes as a LeRobot dataset folder,
and a LeRobot dataset of a hand of our layout as a dexjax demos folder.

The folder (LeRobot's codebase_version "v3.0", as ``LeRobotDataset.create`` + ``save_episode``
write it; everything in chunk 0, file 0):

    meta/info.json                            fps, features (dtype, shape, names), totals, paths
    meta/stats.json                           min, max, mean, std, count, q01..q99 per feature
    meta/tasks.parquet                        task_index, the task string as the pandas index
    meta/episodes/chunk-000/file-000.parquet  one row per episode: length, tasks, data and video
                                              ranges, per-episode stats, dexjax/* metadata
    data/chunk-000/file-000.parquet           one row per frame (below)
    videos/observation.images.<camera>/chunk-000/file-000.mp4   every episode, one after the
                                              other (H.264), where a renderer runs

Per frame t of an episode: observation.state [25] and observation.object_pose [7], measured
*before* action [25] t (the dexjax.spaces layout; names carry the units: ``thumb_cmc_rad`` ...,
``wrist_x_m`` ..., ``wrist_rot6d_r00`` ... (rot6d = [R[:, 0], R[:, 1]] of world <- wrist, unitless),
``object_x_m`` ..., ``object_qw`` ...), timestamp t / fps (s), frame_index, episode_index, index
(global frame), task_index. Values are float32, LeRobot's convention. info.json is written last:
a folder is complete only when it has one.

Demos export as they are (``dexjax demos make``: actions, the robot state measured in the
validation replay, the processed object track). Evaluation episodes (kept by ``dexjax evaluate``
as executed actions) are replayed in C MuJoCo (dexjax.analysis.video.replay, which reproduces a
C-MuJoCo episode exactly) for their clean measured states; the noisy observations the policy saw
are not kept. Import reads such a folder back (the layout is checked feature by feature) and puts
the episodes through ``dexjax demos``' validation (dexjax.sim.demos: check_demo, the open-loop
replay with the lift and final-position tests, the task from the passed demos), and with
``preprocess`` first through its resampling, filtering and DTW alignment.

Needs pyarrow (the optional extra ``dexjax[lerobot]``); videos need ``dexjax[video]``.
Modules: ``layout`` (the folder's paths, feature names, the Episode, LeRobot's statistics),
``export`` (dexjax demos and kept evaluation episodes -> a dataset folder, with video), ``load``
(a dataset folder -> dexjax episodes -> a validated dexjax demos folder).
"""
