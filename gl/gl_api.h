// drrlab: the OpenGL entry points the GL renderer uses, loaded from the current context's
// getProcAddress (OSMesaGetProcAddress or eglGetProcAddress) into one table.
//
// Written by hand (about 60 pointers) rather than with GLEW: Debian's GLEW resolves through GLX,
// which neither an OSMesa nor an EGL device context has, and linking libGL/libOpenGL beside
// libOSMesa would give two definitions of every gl* symbol. The binary therefore links libOSMesa and
// libEGL only and calls GL through this table.
#pragma once

#include <GL/glcorearb.h>

#include <functional>
#include <string>

namespace drrlab::gl {

#define DRRLAB_GL_FUNCTIONS(X)                               \
  X(PFNGLGETSTRINGPROC, GetString)                           \
  X(PFNGLGETINTEGERVPROC, GetIntegerv)                       \
  X(PFNGLGETERRORPROC, GetError)                             \
  X(PFNGLGENTEXTURESPROC, GenTextures)                       \
  X(PFNGLDELETETEXTURESPROC, DeleteTextures)                 \
  X(PFNGLBINDTEXTUREPROC, BindTexture)                       \
  X(PFNGLTEXPARAMETERIPROC, TexParameteri)                   \
  X(PFNGLTEXPARAMETERFVPROC, TexParameterfv)                 \
  X(PFNGLTEXIMAGE2DPROC, TexImage2D)                         \
  X(PFNGLTEXIMAGE3DPROC, TexImage3D)                         \
  X(PFNGLTEXSUBIMAGE2DPROC, TexSubImage2D)                   \
  X(PFNGLPIXELSTOREIPROC, PixelStorei)                       \
  X(PFNGLACTIVETEXTUREPROC, ActiveTexture)                   \
  X(PFNGLGENFRAMEBUFFERSPROC, GenFramebuffers)               \
  X(PFNGLDELETEFRAMEBUFFERSPROC, DeleteFramebuffers)         \
  X(PFNGLBINDFRAMEBUFFERPROC, BindFramebuffer)               \
  X(PFNGLFRAMEBUFFERTEXTURE2DPROC, FramebufferTexture2D)     \
  X(PFNGLCHECKFRAMEBUFFERSTATUSPROC, CheckFramebufferStatus) \
  X(PFNGLDRAWBUFFERSPROC, DrawBuffers)                       \
  X(PFNGLREADBUFFERPROC, ReadBuffer)                         \
  X(PFNGLVIEWPORTPROC, Viewport)                             \
  X(PFNGLSCISSORPROC, Scissor)                               \
  X(PFNGLENABLEPROC, Enable)                                 \
  X(PFNGLDISABLEPROC, Disable)                               \
  X(PFNGLBLENDFUNCPROC, BlendFunc)                           \
  X(PFNGLBLENDEQUATIONPROC, BlendEquation)                   \
  X(PFNGLCOLORMASKPROC, ColorMask)                           \
  X(PFNGLCLEARCOLORPROC, ClearColor)                         \
  X(PFNGLCLEARPROC, Clear)                                   \
  X(PFNGLREADPIXELSPROC, ReadPixels)                         \
  X(PFNGLCOPYTEXSUBIMAGE2DPROC, CopyTexSubImage2D)           \
  X(PFNGLFINISHPROC, Finish)                                 \
  X(PFNGLCREATESHADERPROC, CreateShader)                     \
  X(PFNGLSHADERSOURCEPROC, ShaderSource)                     \
  X(PFNGLCOMPILESHADERPROC, CompileShader)                   \
  X(PFNGLGETSHADERIVPROC, GetShaderiv)                       \
  X(PFNGLGETSHADERINFOLOGPROC, GetShaderInfoLog)             \
  X(PFNGLDELETESHADERPROC, DeleteShader)                     \
  X(PFNGLCREATEPROGRAMPROC, CreateProgram)                   \
  X(PFNGLATTACHSHADERPROC, AttachShader)                     \
  X(PFNGLLINKPROGRAMPROC, LinkProgram)                       \
  X(PFNGLGETPROGRAMIVPROC, GetProgramiv)                     \
  X(PFNGLGETPROGRAMINFOLOGPROC, GetProgramInfoLog)           \
  X(PFNGLDELETEPROGRAMPROC, DeleteProgram)                   \
  X(PFNGLUSEPROGRAMPROC, UseProgram)                         \
  X(PFNGLGETUNIFORMLOCATIONPROC, GetUniformLocation)         \
  X(PFNGLUNIFORM1IPROC, Uniform1i)                           \
  X(PFNGLUNIFORM1FPROC, Uniform1f)                           \
  X(PFNGLUNIFORM2FPROC, Uniform2f)                           \
  X(PFNGLUNIFORM4FPROC, Uniform4f)                           \
  X(PFNGLUNIFORM3IPROC, Uniform3i)                           \
  X(PFNGLUNIFORM2IPROC, Uniform2i)                           \
  X(PFNGLUNIFORMMATRIX4FVPROC, UniformMatrix4fv)             \
  X(PFNGLGENVERTEXARRAYSPROC, GenVertexArrays)               \
  X(PFNGLBINDVERTEXARRAYPROC, BindVertexArray)               \
  X(PFNGLDELETEVERTEXARRAYSPROC, DeleteVertexArrays)         \
  X(PFNGLDRAWARRAYSPROC, DrawArrays)                         \
  X(PFNGLDRAWARRAYSINSTANCEDPROC, DrawArraysInstanced)

struct GlApi {
#define DRRLAB_GL_DECLARE(type, name) type name = nullptr;
  DRRLAB_GL_FUNCTIONS(DRRLAB_GL_DECLARE)
#undef DRRLAB_GL_DECLARE
  // Loads every entry point; throws drrlab::Error naming the first one missing (`what` names the
  // context, e.g. "OSMesa").
  void load(const std::function<void*(const char*)>& get_proc, const std::string& what);
  // Throws naming `what` when glGetError reports an error.
  void check(const std::string& what) const;
};

}  // namespace drrlab::gl
