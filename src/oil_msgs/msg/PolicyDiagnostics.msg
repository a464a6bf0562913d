# What the policy server did in its last cycle, and counts since activation.
std_msgs/Header header                      # stamp: when the command was published
string policy_id
builtin_interfaces/Time observation_stamp   # stamp of the observation the command came from
float64 inference_time_ms
string status               # "ok", "safe_command", "no_command", "inactive"
string reason               # why the last cycle was not "ok", empty otherwise
uint64 commands_published
uint64 safe_commands
uint64 stale_observations
uint64 invalid_observations  # wrong size, NaN or infinite
uint64 missing_topics
uint64 no_commands           # cycles with neither an action nor a safe command (safe_command none, or nothing to hold)
uint64 policy_loads          # checkpoints swapped in through ~/load since start
# Shadow mode (a bag replayed): the policy's actions against the recorded commands
uint64 compared_commands
float64[] action_error_mean_abs  # per action dimension, spec order
# Cameras (the spec's image entries), in spec order: each one's latest frame
string[] camera_names
float64[] camera_age_ms      # now minus the frame's header stamp (NaN: no frame yet)
float64[] camera_decode_ms   # decoding it (decode, crop, resize: oil_nodes.camera.preprocess)
builtin_interfaces/Time[] camera_stamp  # that frame's header stamp
uint32[] camera_crc32        # zlib.crc32 of the frame the policy saw (H x W x C bytes, as a dataset stores it)
