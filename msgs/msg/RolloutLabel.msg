# Success or failure of one policy rollout, from an operator or the simulator's check.
# Published on /athena/rollout_labels; the labeler validates it and stores it in the bag.

# a person judged the rollout; overrides automatic labels
string SOURCE_OPERATOR='operator'
# an automatic success check (for example the simulator)
string SOURCE_AUTO='auto'

string episode_id                 # rollout episode id as returned by recorder/start_episode
bool success                      # true: return R = +1; false: R = -1 (paper Eq. 2)
string source                     # SOURCE_OPERATOR or SOURCE_AUTO
builtin_interfaces/Time stamp     # when the judgement was made
string note                       # free text, e.g. why it failed (may be empty)
