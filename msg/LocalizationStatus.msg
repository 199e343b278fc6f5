# Outcome of localizing one camera frame; published for every frame, failures included.

# status values
uint8 OK = 0
uint8 LOST = 1            # the localizer ran but found no trustworthy pose
uint8 NO_CAMERA_INFO = 2  # no CameraInfo received yet for this image
uint8 BAD_INPUT = 3       # malformed image, wrong encoding, size mismatch, bad prior, ...
uint8 NO_MAP = 4          # no valid map loaded
uint8 WAITING_FOR_TRANSFORM = 5  # the camera mount (base_frame -> image frame) is not on TF yet

# pose_source values
uint8 SOURCE_NONE = 0
uint8 SOURCE_SPARSE = 1   # sparse stage only (dense refinement disabled or failed)
uint8 SOURCE_DENSE = 2    # dense refinement
uint8 SOURCE_PRIOR = 3    # dense refinement started from the prior pose (sparse stage skipped)

uint8 MODE_SINGLE_SHOT = 0  # localized from this image alone (sparse stage, then dense)
uint8 MODE_TRACKING = 1     # dense stage started at the pose predicted from the last frames

std_msgs/Header header    # stamp and frame of the image this status is about
uint8 status
uint8 pose_source
string reason             # human-readable; empty when status is OK
uint8 mode                # MODE_*: how this frame was localized
string fallback_reason    # why a tracking node relocalized this frame; empty when tracked

# inliers and matches
uint32 sparse_inliers
uint32 dense_inliers
uint32 dense_matches      # dense matches before condensing (last iteration)
uint32 condensed_matches  # matches kept by K-means condensing (last iteration)
uint32 dense_iterations   # dense iterations run on this frame (kept or not)

# per-stage wall-clock times, seconds
float32 time_descriptors
float32 time_detection
float32 time_sparse_matching
float32 time_sparse_pnp
float32 time_render
float32 time_coarse_match
float32 time_fine_match
float32 time_clustering
float32 time_dense_pnp
float32 time_total
float32 latency           # image stamp to publication, seconds

uint32 frames_dropped     # frames replaced by a newer one before processing, since start

# where the worker's time went on this frame, so that a slow frame says what it was
float32 queue_wait        # receipt of the image to the worker taking it, seconds
float32 cpu_time          # CPU seconds of the worker thread on this frame
float32 process_cpu_time  # CPU seconds of the whole process meanwhile (cores busy x time)
uint32 voluntary_switches    # the worker gave up the CPU (waited: a lock, the GIL, I/O)
uint32 involuntary_switches  # the worker was preempted by another runnable thread or process
uint32 page_faults        # minor and major page faults of the worker thread
uint32 gc_collections     # garbage collections meanwhile (any thread; every thread stops)
float32 gc_time           # their time, seconds
string slowest_stage      # what the slowest stage did; starts with 'stall: ' when a stage took
                          # more than 3x its running median
