// placeholder
#include "registration/imaging_chain.h"
