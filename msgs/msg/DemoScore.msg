# The curation score of one demonstration (an element of CurationResult.demos).

string episode_id                 # demo episode id
string task                       # task of the demo
float64 score                     # method's score; higher is kept first (MII utility for athena)
bool kept                         # true if the demo is in the retained set (granularity
                                  # segment: a stretch of it is kept; weights: a frame weighs > 0)
