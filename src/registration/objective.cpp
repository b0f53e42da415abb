// placeholder
#include "registration/objective.h"
