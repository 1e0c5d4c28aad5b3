# Which demonstrations to keep, with every demo's score. Published by the curator on
# /athena/retained_demos (reliable, transient_local, depth 1).

std_msgs/Header header            # stamp: when curation finished
string dataset                    # dataset curated (directory under the bag root)
string method                     # athena | global | random | oracle | tss | distillation
float64 ratio                     # filtering ratio rho: fraction of demos removed, in [0, 1)
string checkpoint_id              # id (content hash) of the policy checkpoint used for influence
DemoScore[] demos                 # every demo of the dataset, kept or not
TaskCount[] tasks                 # per-task totals and kept counts
uint32 rollouts_used              # labeled rollouts that entered the influence scores
string[] skipped                  # episodes left out (unreadable or unusable): path and reason
