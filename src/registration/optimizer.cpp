// placeholder
#include "registration/optimizer.h"
namespace drrlab::registration {}
