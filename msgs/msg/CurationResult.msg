# Which demonstrations to keep, with every demo's score. Published by the curator on
# /athena/retained_demos (reliable, transient_local, depth 1).

std_msgs/Header header            # stamp: when curation finished
string dataset                    # dataset curated (directory under the bag root)
string method                     # the curation method (athena_ros/curation/methods/)
float64 ratio                     # filtering ratio rho: fraction of demos removed, in [0, 1)
                                  # (granularity segment: of frames; weights: of frame weight)
string granularity                # demo (whole demos), segment (harmful stretches removed) or
                                  # weights (a weight per frame): curation.stretches
string result_file                # the result JSON the curator wrote; for segment and weights
                                  # its "frames" list every demo's stretches and weights
string checkpoint_id              # id (content hash) of the policy checkpoint used for influence
string source_format              # reader(s) of the dataset: rosbag2, lerobot, aloha-hdf5 (+)
string mapping                    # the topic mapping the demos were read with: an installed
                                  # name or a YAML path; read the kept demos with exactly it
string mapping_hash               # content hash of that mapping (TopicMapping.digest)
string adapter                    # the policy plug-in that scored them ("" our policy)
DemoScore[] demos                 # every demo of the dataset, kept or not
TaskCount[] tasks                 # per-task totals and kept counts
uint32 rollouts_used              # labeled rollouts that entered the influence scores
string[] skipped                  # episodes left out (unreadable or unusable): path and reason
