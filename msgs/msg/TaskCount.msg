# Demos of one task before and after curation (an element of CurationResult.tasks).

string task                       # task string
uint32 total                      # demos of this task in the dataset
uint32 kept                       # demos of this task retained
